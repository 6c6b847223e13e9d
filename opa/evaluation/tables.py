"""The evaluation's table, like the paper's Table I, and the number formats it uses."""
from __future__ import annotations

import math
from typing import Any

from opa.evaluation.metrics import FRAME_METRICS


def finite_or_none(obj: Any) -> Any:
    """The report with NaN / inf replaced by None, so the JSON is valid for strict parsers."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [finite_or_none(v) for v in obj]
    return obj


def fmt(value: float | None, digits: int) -> str:
    """A number for a table; "–" for a missing one (None or NaN)."""
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def as_trained_name(name: str) -> str:
    """The row (and drawing) name of a guarded model's (model.fallback) own frames, without its guard."""
    return f"{name} (as trained)"


def scored_models(report: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The report's models in table order, each guarded one (model.fallback) followed by its frames as trained
    (its entry's ``as_trained``) under :func:`as_trained_name`."""
    out: dict[str, dict[str, Any]] = {}
    for name, v in report["models"].items():
        out[name] = v
        if v.get("as_trained"):
            out[as_trained_name(name)] = v["as_trained"]
    return out


def guarded_lines(report: dict[str, Any]) -> list[str]:
    """One line per guarded model: the steps at which its frame is the input frame (model.fallback)."""
    lines = []
    for n, v in report["models"].items():
        steps = v.get("guarded_steps") or v.get("fallback_steps")  # the key of reports written before the rows
        if steps:
            trained = f"; {as_trained_name(n)} is its own frames there" if v.get("as_trained") else ""
            lines.append(f"{n}: step(s) {', '.join(map(str, steps))} are the input frame, guarded "
                         f"(model.fallback: at its last validation it did not beat copy-last there, or had one clip to show it){trained}")
    return lines


def metric_rows(report: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the Table I layout: model, metric, each step and the mean as mean ± stderr; a guarded
    model (model.fallback) has rows as guarded under its name and as trained below them."""
    models = scored_models(report)
    k = report["protocol"]["horizon"]
    head = ["model", "metric"] + [f"step {i + 1}" for i in range(k)] + ["mean"]
    rows = []
    for name, v in models.items():
        for m in FRAME_METRICS:
            if m not in v:
                continue
            d = 6 if m in ("mse", "lpips") else (2 if m == "psnr" else 4)
            cell = lambda s: f"{fmt(s['mean'], d)} ± {fmt(s['stderr'], d)}"  # noqa: E731
            rows.append([name, m.upper()] + [cell(s) for s in v[m]["per_step"]] + [cell(v[m])])
    # The number that says whether a predictor is worth using: its MSE over copying the input frame's,
    # on the same clips of the same run (below 1 beats it).
    base = models.get("copy-last", {}).get("mse")
    if base is not None:
        for name, v in models.items():
            if name == "copy-last" or "mse" not in v:
                continue
            paired = v.get("mse_vs_copy_last")
            if paired:  # with the stderr paired by clip
                cell = lambda s: f"{fmt(s['ratio'], 3)} ± {fmt(s['stderr'], 3)}"  # noqa: E731
                rows.append([name, "MSE / copy-last"] + [cell(s) for s in paired["per_step"]] + [cell(paired)])
            else:  # a report from before the paired errors
                ratio = lambda a, b: fmt(a["mean"] / b["mean"] if b["mean"] else None, 3)  # noqa: E731
                rows.append([name, "MSE / copy-last"] + [ratio(a, b) for a, b in zip(v["mse"]["per_step"],
                                                                                   base["per_step"])]
                            + [ratio(v["mse"], base)])
    for name, v in models.items():
        if "sharpness" in v:
            sh = v["sharpness"]
            rows.append([name, "sharpness (moved boxes)"] + [fmt(x, 3) for x in sh["per_step"]] + [fmt(sh["mean"], 3)])
    return head, rows


def motion_line(motion: dict[str, Any]) -> str:
    """One line of :func:`motion_summary`: the model's mean squared centre error per step beside ``static``'s."""
    steps = motion["per_step"]
    ms = ", ".join(fmt(s["ms"], 1) for s in steps)
    sms = ", ".join(fmt(s["static_ms"], 1) for s in steps)
    ratio = ", ".join(fmt(s["ms_ratio"], 3) for s in steps)
    a = motion["all"]
    return (f"mean squared centre error (px^2) per step {ms} against static (every box held) {sms}: "
            f"ratio {ratio}, all steps {fmt(a['ms_ratio'], 3)} (mean error {fmt(a['mean'], 2)} vs static "
            f"{fmt(a['static_mean'], 2)} px, {a['n']} object-steps)")


def format_table(report: dict[str, Any], markdown: bool = True) -> str:
    """One table like the paper's Table I: a row per model, mean +- standard error per step and overall."""
    models = report["models"]
    head, rows = metric_rows(report)
    lines = [f"{report['split']} split of {report['data']}, {report['clips']} clips; "
             f"{report['notes']['mse']}; mean ± standard error over clips"]
    if not report["lpips_available"]:
        lines.append(report["notes"]["lpips"])
    if markdown:
        lines += ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
    else:
        widths = [max(len(str(r[i])) for r in [head] + rows) for i in range(len(head))]
        lines += ["  ".join(str(c).ljust(w) for c, w in zip(r, widths)) for r in [head] + rows]
    lines += guarded_lines(report)
    obj = {n: v["objects"] for n, v in models.items() if "objects" in v}
    if obj:
        lines += ["", "Objects (matched to ground truth at the input frame, IoU >= 0.5): centre error in pixels "
                      f"at {report['protocol']['size']} px, mask IoU, per step"]
        for n, o in obj.items():
            ce = ", ".join(fmt(s["mean"], 2) for s in o["centre_error_px"])
            iou = ", ".join(fmt(s["mean"], 3) for s in o["mask_iou"])
            false = f", {o['false_entities']} of {o['entities']} entities false" if "entities" in o else ""
            moving = (f" ({o['moving_matched']}/{o['moving']} of those that move)" if "moving" in o else "")
            lines.append(f"- {n}: {o['matched']}/{o['objects']} objects matched{moving}{false}; centre error {ce}; "
                         f"mask IoU {iou}")
            if "motion" in o:
                lines.append("  " + motion_line(o["motion"]))
            for group, what in (("moving", "moving by then"), ("resting", "at rest")):
                if f"motion_{group}" in o:
                    lines.append(f"  of the objects {what}: " + motion_line(o[f"motion_{group}"]))
            if o.get("false_entities") and "false_entity_move_px" in o:
                moves = ", ".join(fmt(s["mean"], 2) for s in o["false_entity_move_px"])
                lines.append(f"  the false entities' centres moved {moves} px from their input boxes (mean per step)")
    return "\n".join(lines)
