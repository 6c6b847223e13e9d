"""``opa evaluate``: a trained model and its baselines on the same test clips, one table.

A model is named by a checkpoint file, an exported model (``opa export``) or a run folder
(``opa train --out``; its ``checkpoints/best.ckpt``, else ``last.ckpt``). Baselines are ``copy-last`` (no
training), ``static`` (the evaluated model with its D's boxes held: what D's motion is worth), the
ceilings ``gt-shift``, ``gt-shift-inpaint`` and ``gt-shift-fill`` (``opa.baselines.ceilings``: they read the true
future, to bound what moving object pixels can buy), ``NAME=PATH``, or a bare ``NAME`` found as a run folder beside the
evaluated run (``runs/opa`` and ``runs/nofactor``, as ``opa quickstart`` lays them out).
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

from opa import config as config_lib
from opa.training.checkpoint import checkpoint_of, load_run, run_dir_of
from opa.baselines.ceilings import CEILINGS
from opa.evaluation.figures import write_figures
from opa.evaluation.loop import CopyLast, EvalConfig, evaluate, guarded_steps
from opa.evaluation.tables import as_trained_name, finite_or_none, format_table
from opa.io import atomic_write_json, atomic_write_text
from opa.training.config import METHODS
from opa.viz import write_index


def resolve_models(checkpoint: str | Path, baselines: list[str], prefer: str = "best"
                   ) -> dict[str, tuple[str, Path | None]]:
    """Name -> (method, checkpoint) of the evaluated model and each baseline, in table order; a run folder
    gives its ``prefer`` checkpoint (best or last)."""
    main = checkpoint_of(checkpoint, prefer)
    run = run_dir_of(main)
    out: dict[str, tuple[str, Path | None]] = {}
    for item in baselines:
        name, _, where = item.partition("=")
        name = name.strip()
        if not name:
            continue
        if (name == "copy-last" or name in CEILINGS) and not where:
            out[name] = (name, None)
            continue
        if name == "static" and not where:
            out[name] = ("static", main)  # the evaluated model itself, its D's boxes held
            continue
        if where:
            out[name] = ("", checkpoint_of(where, prefer))
        elif name in METHODS:
            sibling = run.parent / name
            if not sibling.is_dir():
                raise FileNotFoundError(f"baseline {name}: no run folder {sibling}; train it with "
                                        f"`opa train DATA --model {name} --out {sibling}` or pass {name}=PATH")
            out[name] = ("", checkpoint_of(sibling, prefer))
        else:
            raise ValueError(f"unknown baseline {name!r}: use copy-last, static, {', '.join(CEILINGS)}, "
                             f"NAME=CHECKPOINT, or one of {METHODS}")
    return {"__main__": ("", main), **out}


def evaluate_run(data: str | Path, checkpoint: str | Path, baselines: list[str], out: str | Path | None,
                 cfg: EvalConfig, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Evaluate; write ``metrics.json``, ``metrics.md``, the figures and ``index.html`` into ``out``."""
    specs = resolve_models(checkpoint, baselines, cfg.prefer)
    main_ckpt = specs["__main__"][1]
    assert main_ckpt is not None
    out = Path(out) if out is not None else run_dir_of(main_ckpt) / f"eval-{cfg.split}"
    out.mkdir(parents=True, exist_ok=True)
    models: dict[str, Any] = {}
    sources: dict[str, str | None] = {}
    for name, (method, ckpt) in specs.items():
        if method == "copy-last":
            models[name], sources[name] = CopyLast(), None
            continue
        if method in CEILINGS:
            models[name], sources[name] = CEILINGS[method](), None
            continue
        model, trained = load_run(ckpt)
        if method == "static":
            if not hasattr(getattr(model, "dynamics", None), "hold_boxes"):
                raise ValueError(f"baseline static: {ckpt} is a {model.method} model, which has no dynamics D "
                                 f"of object boxes to hold")
            model.dynamics.hold_boxes = True
        key = model.method if name == "__main__" else name
        n = 2
        while key in models:  # two runs of one method: number them, the paths are in "checkpoints"
            key = f"{model.method}-{n}"
            n += 1
        models[key], sources[key] = model, str(ckpt)
        log(f"{key}: {ckpt}")
        guarded = [k for k in guarded_steps(model) if k <= cfg.clips.horizon]
        if guarded:
            log(f"{key}: model.fallback guards step(s) {', '.join(map(str, guarded))} (the input frame there); "
                f"its own frames are scored too, as {as_trained_name(key)}")
        camera = getattr(getattr(model, "cfg", None), "camera", "still")
        c, start = trained.clips.context, cfg.clips.start - (trained.clips.context - cfg.clips.context) * cfg.clips.stride
        if name == "__main__" and camera != "still" and c > cfg.clips.context and start >= 0:
            # A camera model sees the camera only between its context frames: it is scored as it predicts, on the
            # same predicted frames (every model's clips then hold the frames before the input too).
            log(f"{key}: model.camera {camera} learnt from {c} context frames: clips read {c}, from frame {start}, "
                f"so the input and predicted frames are those of --start {cfg.clips.start}")
            cfg = replace(cfg, clips=replace(cfg.clips, context=c, start=start))
        elif c > cfg.clips.context:
            # Not an error: one input frame is the paper's protocol, and scoring a model on it is a fair question.
            lost = "" if cfg.clips.context > 1 or not hasattr(model, "dynamics") else "; its entities start at rest" + (
                f" and its model.camera {camera} predicts as if the camera stood still" if camera != "still" else "")
            hint = (f"give --start {start} clips.context={c} for the same predicted frames" if start >= 0
                    else f"these clips start too early for {c} frames before the input")
            log(f"{key}: it learnt from {c} context frames and these clips give {cfg.clips.context}{lost} ({hint})")
        if name == "__main__" and model.image_size != cfg.clips.size:
            log(f"clips at the model's {model.image_size} px (not {cfg.clips.size})")
            cfg = replace(cfg, clips=replace(cfg.clips, size=model.image_size))
    config_lib.save(cfg, out / "config.yaml")
    report, draw = evaluate(models, data, cfg, log=log)
    report["checkpoints"] = sources
    atomic_write_json(out / "metrics.json", finite_or_none(report))
    atomic_write_text(out / "metrics.md", format_table(report) + "\n")
    figures = write_figures(out, report, draw)
    atomic_write_json(out / "figures.json", figures)
    write_index(out / "index.html", f"opa evaluate: {data} ({cfg.split})", figures)
    return {"report": report, "out": str(out), "figures": figures}

