"""``opa report RUN``: one self-contained HTML page of a training run.

It gathers what the other stages wrote (nothing is recomputed): the resolved
configuration, the metrics table against the baselines and its per-step curves
(``opa evaluate``), the training loss curve (CSV logs), the qualitative grid
(Fig. 3), the object-centric composite (Fig. 6), pseudo-label examples (Fig. 4,
``opa pseudo-label --viz``) with their quality, and detections before and after
the segmenter's training (Fig. 5, ``opa pretrain-seg``) with its AP. Images are
embedded, so the page can be mailed or archived alone. A missing part is named
on the page with the command that makes it.
"""
from __future__ import annotations

import base64
import csv
import html
from pathlib import Path
from typing import Any

from opa.evaluation.tables import fmt, guarded_lines, metric_rows
from opa.io import atomic_write_text, read_json
from opa.viz import save_figure

MAX_IMAGES = 8


def _img(path: Path, caption: str) -> str:
    mime = {"png": "image/png", "gif": "image/gif", "jpg": "image/jpeg"}.get(path.suffix.lstrip(".").lower(),
                                                                             "image/png")
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return (f'<figure><img src="data:{mime};base64,{data}" alt="{html.escape(path.name)}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _missing(what: str, how: str) -> str:
    return f'<p class="missing">No {html.escape(what)} yet: <code>{html.escape(how)}</code></p>'


def _table(head: list[str], rows: list[list[str]]) -> str:
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{th}</tr>{body}</table>"


def metrics_table(report: dict[str, Any]) -> str:
    out = _table(*metric_rows(report))
    # model.fallback: the steps a guarded model copies, beside its as-trained rows in the table.
    out += "".join(f"<p>{html.escape(line)}</p>" for line in guarded_lines(report))
    obj_rows = []
    for name, v in report["models"].items():
        o = v.get("objects")
        if o:
            motion = o.get("motion")  # reports written before the static comparison lack it
            steps = motion["per_step"] if motion else []
            obj_rows.append([name, f"{o['matched']}/{o['objects']}",
                             ", ".join(fmt(s["mean"], 2) for s in o["centre_error_px"]),
                             ", ".join(fmt(s["ms"], 1) for s in steps) or "–",
                             ", ".join(fmt(s["static_ms"], 1) for s in steps) or "–",
                             fmt(motion["all"]["ms_ratio"], 3) if motion else "–",
                             ", ".join(fmt(s["mean"], 3) for s in o["mask_iou"])])
    if obj_rows:
        out += ("<p>Objects matched to ground truth at the input frame (IoU ≥ 0.5), per predicted step; "
                "static holds every box where it was found (below 1: D's motion beats not moving):</p>"
                + _table(["model", "matched", "centre error (px)", "mean sq. error (px²)", "static's (px²)",
                          "ratio to static, all steps", "mask IoU"], obj_rows))
    return out


def loss_curve(run: Path, path: Path) -> Path | None:
    """train/L and train/L_pred against the step, from the run's CSV logs (logs/version_*: every start and resume of the run)."""
    files = sorted((run / "logs").glob("version_*/metrics.csv"))
    points: dict[str, list[tuple[int, float]]] = {}
    for f in files:
        with open(f, newline="") as fh:
            for row in csv.DictReader(fh):
                for key in ("train/L", "train/L_pred", "val/mse", "val/mse_copy_last"):
                    if row.get(key):
                        points.setdefault(key, []).append((int(row["step"]), float(row[key])))
    if not points:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 3))
    for key, ax in (("train/L", axes[0]), ("train/L_pred", axes[0]), ("val/mse", axes[1]),
                    ("val/mse_copy_last", axes[1])):
        if key in points:
            xs, ys = zip(*sorted(points[key]))
            ax.plot(xs, ys, label=key, marker="." if key.startswith("val") else None)
    for ax, title in zip(axes, ("training loss", "validation MSE")):
        ax.set_xlabel("step")
        ax.set_title(title)
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    fig.tight_layout()
    return save_figure(fig, path)


def _eval_dirs(run: Path) -> list[Path]:
    return sorted(p.parent for p in run.glob("eval-*/metrics.json"))


def build_report(run: str | Path, out: str | Path | None = None) -> Path:
    """Write ``RUN/report.html`` (or ``out``) and return its path."""
    run = Path(run)
    if not (run / "config.yaml").is_file():
        raise FileNotFoundError(f"{run}: not a run folder (no config.yaml; made by opa train)")
    out = Path(out) if out is not None else run / "report.html"
    info = read_json(run / "run.json") if (run / "run.json").is_file() else {}
    data = Path(info["data"]) if info.get("data") else None
    parts: list[str] = [f"<h1>OPA run {html.escape(str(run))}</h1>"]
    if info:
        status = "finished" if info.get("finished") else "not finished"
        parts.append(f"<p>method <b>{html.escape(str(info.get('method')))}</b>, data "
                     f"<code>{html.escape(str(data))}</code>, {status}"
                     + (f", {info['steps']} steps" if "steps" in info else "") + "</p>")

    parts.append("<h2>Prediction metrics against the baselines</h2>")
    evals = _eval_dirs(run)
    for ev in evals:
        rep = read_json(ev / "metrics.json")
        parts.append(f"<h3>{html.escape(rep['split'])} split of {html.escape(Path(rep['data']).name)}, {rep['clips']} clips "
                     f"(start {rep['protocol']['start']}, stride {rep['protocol']['stride']}, "
                     f"{rep['protocol']['context']} input, {rep['protocol']['horizon']} predicted, "
                     f"{rep['protocol']['size']} px)</h3>")
        parts.append("<p>" + "; ".join(html.escape(f"{k}: {v}") for k, v in rep["notes"].items()) + "</p>")
        parts.append(metrics_table(rep))
        figures = read_json(ev / "figures.json") if (ev / "figures.json").is_file() else []
        curves = [f for f in figures if f[1] == "curves.png"]
        if curves:
            parts.append(_img(ev / "curves.png", curves[0][0]))
        qual = [f for f in figures if f[1].startswith("qualitative_") and f[1].endswith(".png")]
        objs = [f for f in figures if f[1].startswith("objects_")]
        parts.append("<h3>Qualitative results (Fig. 3)</h3>")
        parts.extend(_img(ev / f, c) for c, f in qual[:MAX_IMAGES])
        gifs = [f for f in figures if f[1].endswith(".gif")]
        parts.extend(_img(ev / f, c) for c, f in gifs[:2])
        parts.append("<h3>The object-centric view (Fig. 6)</h3>")
        parts.extend(_img(ev / f, c) for c, f in objs[:MAX_IMAGES] if (ev / f).is_file())
        if not objs:
            parts.append("<p>(no object-centric model in this evaluation)</p>")
    if not evals:
        parts.append(_missing("evaluation", f"opa evaluate DATA --checkpoint {run} --baselines copy-last"))

    parts.append("<h2>Training</h2>")
    curve = loss_curve(run, run / "loss_curve.png")
    parts.append(_img(curve, "loss and validation MSE per step") if curve else _missing("training logs", "opa train"))

    parts.append("<h2>Pseudo labels from motion (Fig. 4)</h2>")
    if data is not None and (data / "labels").is_dir():
        rows = []
        for split in ("train", "val", "test"):
            q = data / "labels" / f"quality_{split}.json"
            if q.is_file():
                d = read_json(q)
                mv = d.get("moved", {})
                rows.append([split, f"{d.get('pseudo_masks', 0)}", fmt(mv.get("precision"), 3), fmt(mv.get("recall"), 3),
                             fmt(d.get("precision"), 3), fmt(d.get("recall"), 3)])
        if rows:
            parts.append("<p>Against simulator ground truth, one-to-one at mask IoU 0.5:</p>" + _table(
                ["split", "pseudo masks", "moved: precision", "moved: recall", "all: precision", "all: recall"], rows))
        viz = sorted((data / "labels" / "viz").glob("*.png"))
        parts.extend(_img(p, p.stem) for p in viz[:4])
        if not viz:
            parts.append(_missing("pseudo-label figures", f"opa pseudo-label {data} --viz 8"))
    else:
        parts.append(_missing("pseudo labels", "opa pseudo-label DATA --viz 8"))

    parts.append("<h2>Segmenter before and after training on the pseudo labels (Fig. 5)</h2>")
    seg_dir = Path(info["segmenter"]).parent if info.get("segmenter") else run / "pretrain-seg"
    if (seg_dir / "eval.json").is_file():
        ev = read_json(seg_dir / "eval.json")
        rows = [[when, name, f"{ev[when][name]['objects']}", fmt(ev[when][name]["box"]["AP50"], 3),
                 fmt(ev[when][name]["mask"]["AP"], 3), fmt(ev[when][name]["mask"]["AP50"], 3)]
                for when in ("before", "after") if when in ev for name in ("all", "static", "moving")]
        if rows:
            parts.append(f"<p>COCO AP on the {html.escape(ev['split'])} split against ground truth:</p>"
                         + _table(["", "objects", "count", "box AP50", "mask AP", "mask AP50"], rows))
        if "motion_recall" in ev:  # needs no ground truth
            mr = ev["motion_recall"]
            parts.append(f"<p>Of the val split's {mr['masks']} motion masks (pseudo labels on {mr['frames']} frames) "
                         "the segmenter finds, by detection score (OPA's entities are those above model.min_score):</p>"
                         + _table(["score at least", *mr["recall"]], [["found", *[fmt(v, 2) for v in mr["recall"].values()]]]))
        rounds = [e for e in ev.get("rounds", []) if "after" in e]
        if len(rounds) > 1:  # self-training: what each round added and what it gave
            rows = [[f"{e['round']}", f"{e.get('self_training', {}).get('added', 0)}", f"{e['train_images']}",
                     f"{e['steps']}", f"{e['seconds'] / 60:.1f}"]
                    + [fmt(e["after"][name]["mask"]["AP50"], 3) for name in ("all", "static", "moving")]
                    for e in rounds]
            parts.append("<p>Self-training rounds (mask AP50 after each round):</p>" + _table(
                ["round", "self-labelled masks added", "training frames", "steps", "minutes", "all", "static",
                 "moving"], rows))
    last_round = sorted(seg_dir.glob("round*/viz"), key=lambda p: int(p.parent.name[5:] or 0))
    figs = sorted((seg_dir / "viz").glob("detections_*.png")) or (
        sorted(last_round[-1].glob("detections_*.png")) if last_round else [])
    parts.extend(_img(p, f"before | after: {p.stem}") for p in figs[:4])
    if not figs:
        parts.append(_missing("segmenter figures", "opa pretrain-seg DATA --out DIR (with viz > 0)"))

    parts.append("<h2>Configuration</h2><pre>" + html.escape((run / "config.yaml").read_text()) + "</pre>")
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>OPA report: {html.escape(str(run))}</title>
<style>body{{font-family:sans-serif;margin:1.5em;max-width:1400px}} table{{border-collapse:collapse;margin:.5em 0}}
td,th{{border:1px solid #ccc;padding:2px 8px;font-size:small;text-align:right}} th{{background:#f2f2f2}}
figure{{display:inline-block;margin:.5em;vertical-align:top}} img{{image-rendering:pixelated;max-width:100%}}
figcaption{{font-size:small;color:#444}} .missing{{color:#a40}} pre{{background:#f7f7f7;padding:.5em;font-size:small}}
</style></head><body>
{chr(10).join(parts)}
</body></html>
"""
    return atomic_write_text(out, page)
