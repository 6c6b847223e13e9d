"""The evaluation loop: every model on the same clips of a split, frame and object metrics, drawings.

``evaluate`` takes models by the ``Model`` protocol (``rollout``); ``CopyLast``
is the baseline every other model is compared with. The metrics are in
opa.evaluation.metrics and opa.evaluation.objects, the table in opa.evaluation.tables.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Protocol

import numpy as np
import torch
from torch.utils.data import DataLoader

from opa.config import option
from opa.data.clips import ClipConfig, ClipDataset, collate_clips, gt_since
from opa.evaluation.metrics import (FRAME_METRICS, PSNR_CAP, list_summary, load_lpips, mse_per_step, psnr_per_step,
                                    ratio_summary, ssim_per_step, step_summary)
from opa.evaluation.objects import (PER_STEP_OBJECT_KEYS, gradient_energy, motion_summary, moved_regions,
                                    object_errors, sharpness_summary, where_flag)
from opa.evaluation.tables import as_trained_name
from opa.viz import to_uint8


class Model(Protocol):
    def rollout(self, image: torch.Tensor, steps: int, gt: dict[str, torch.Tensor] | None = None
                ) -> list[dict[str, Any]]: ...


@dataclass
class EvalConfig:
    clips: ClipConfig = field(default_factory=ClipConfig)
    split: str = option("test", "split evaluated")
    batch_size: int = option(8, "clips per forward pass")
    lpips: bool = option(True, "compute LPIPS when the AlexNet weights are on this machine")
    samples: int = option(6, "clips drawn in the qualitative figures")
    prefer: Literal["best", "last"] = option(
        "best", "which checkpoint of a run folder (the model and its sibling baselines): best (lowest val/mse) or "
        "last (the model at the end of its budget)")


class CopyLast:
    """The copy-last baseline: the input frame, repeated (no training)."""

    method = "copy-last"

    def rollout(self, image: torch.Tensor, steps: int, gt: dict[str, torch.Tensor] | None = None
                ) -> list[dict[str, Any]]:
        return [{"I_hat": image} for _ in range(steps)]


def guarded_steps(model: Any) -> list[int]:
    """The predicted steps (1-based) at which ``model``'s model.fallback returns the input frame; [] for a model
    without the guard, or whose checkpoint records no losing step."""
    steps = getattr(model, "fallback_steps", None)
    return list(steps()) if callable(steps) else []


@torch.no_grad()
def evaluate(models: dict[str, Model], root: str | Path, cfg: EvalConfig | None = None,
             log: Callable[[str], None] = print) -> tuple[dict[str, Any], dict[str, Any]]:
    """Every model on the same clips of ``cfg.split``: the report (JSON-able) and drawings.

    ``models`` maps a name to anything with ``rollout(image, steps, gt)`` returning per
    step a dict with ``I_hat`` (and, for object-centric models, ``boxes_in``, ``boxes``,
    ``masks``, ``valid``). The drawings are, per model, the predicted frames of the first
    ``cfg.samples`` clips (``frames``: (n, T, H, W, 3) uint8, truth under ``"truth"``) and,
    for object-centric models, the parts of the composite (``parts``).

    A model whose model.fallback guards steps (``fallback_steps()``, OPA) is scored twice from one rollout: as
    guarded under its name (what ``opa predict`` gives), its entry's ``guarded_steps`` naming the steps that are
    the input frame, and as trained (``rollout(..., fallback=False)``) in its entry's ``as_trained``, with the
    same frame metrics and ratio to copy-last; drawn as :func:`opa.evaluation.tables.as_trained_name`.
    """
    from tqdm import tqdm

    cfg = cfg or EvalConfig()
    clips = cfg.clips
    for name, model in models.items():
        size = getattr(model, "image_size", None)
        if size is not None and size != clips.size:
            raise ValueError(f"{name} works at {size} px but the clips are {clips.size} px; set clips.size={size}")
    ds = ClipDataset(root, cfg.split, clips, with_gt=True)
    if len(ds) == 0:
        raise ValueError(f"{root}: no {cfg.split} clips for {clips}")
    lpips_fn, lpips_msg = load_lpips() if cfg.lpips else (None, "LPIPS not requested")
    log(lpips_msg)
    # A step past the horizon changes nothing evaluated here: such a model is scored once.
    guarded = {n: [k for k in guarded_steps(m) if k <= clips.horizon] for n, m in models.items()}
    guarded = {n: ks for n, ks in guarded.items() if ks}
    # Each guarded model's frames as trained are scored under their own key, beside every other model's.
    scored = [s for n in models for s in ([n, as_trained_name(n)] if n in guarded else [n])]
    values: dict[str, dict[str, list[torch.Tensor]]] = {n: {m: [] for m in FRAME_METRICS} for n in scored}
    objects: dict[str, dict[str, list]] = {}
    sharp: dict[str, list[torch.Tensor]] = {n: [] for n in scored}
    sharp_truth: list[torch.Tensor] = []
    draw: dict[str, Any] = {"truth": [], "frames": {n: [] for n in scored}, "parts": {}}
    loader = DataLoader(ds, batch_size=cfg.batch_size, collate_fn=collate_clips)
    for batch in tqdm(loader, desc=f"evaluate {cfg.split}", unit="batch", dynamic_ncols=True):
        frames = batch["frames"]
        gt = batch["gt"]
        context, truth = frames[:, clips.context - 1], frames[:, clips.context:]
        steps = truth.shape[1]
        region = moved_regions(gt, clips.context, steps, frames.shape[-1]) if gt is not None else None
        if region is not None:
            sharp_truth.append(gradient_energy(truth, region))
        need = min(max(0, cfg.samples - len(draw["truth"])), frames.shape[0])
        draw["truth"].extend(np.stack([to_uint8(f) for f in clip]) for clip in frames[:need, clips.context - 1:])
        for name, model in models.items():
            needs = getattr(model, "needs_gt", False)
            wants_masks = getattr(model, "oracle", False) or getattr(model, "needs_masks", False)
            if needs and (gt is None or (wants_masks and "masks" not in gt)):
                raise ValueError(f"{name} needs ground truth ({'boxes and masks' if wants_masks else 'boxes'}), "
                                 f"and the {cfg.split} clips of {root} have none")
            # Ceilings (opa.baselines.ceilings) read the true future; no model ever does.
            # A model that reads earlier context frames gets them and the whole clip's truth; the others
            # see the clip from the input frame on.
            c0 = clips.context - 1
            history = c0 and getattr(model, "takes_history", False)
            seen = gt if history else gt_since(gt, c0)
            seen = {**seen, "future": truth} if getattr(model, "needs_future", False) and seen is not None else seen
            kw = {"history": frames[:, :c0]} if history else {}
            if name in guarded:  # one rollout, scored as trained and as the guard returns it
                own = model.rollout(context, steps, seen, fallback=False, **kw)
                outs = model.guard(context, own)
                runs = [(name, outs), (as_trained_name(name), own)]
            else:
                outs = model.rollout(context, steps, seen, **kw)
                own, runs = outs, [(name, outs)]
            for key, rolled in runs:
                pred = torch.stack([o["I_hat"] for o in rolled], 1).float().clamp(0, 1)
                v = values[key]
                v["mse"].append(mse_per_step(pred, truth))
                v["psnr"].append(psnr_per_step(pred, truth))
                v["ssim"].append(ssim_per_step(pred, truth))
                if lpips_fn is not None:
                    v["lpips"].append(lpips_fn(pred.flatten(0, 1), truth.flatten(0, 1)).view(pred.shape[:2]))
                if region is not None:
                    sharp[key].append(gradient_energy(pred, region))
                if need:
                    draw["frames"][key].extend(
                        np.stack([to_uint8(context[i])] + [to_uint8(p) for p in pred[i]]) for i in range(need))
            # The guard changes frames only: the objects (D's boxes and masks) are the same in both.
            if gt is not None and "boxes_in" in outs[0]:
                errs = object_errors(outs, gt, clips.context, frames.shape[-1])
                acc = objects.setdefault(name, {
                    **{key: [[] for _ in range(steps)] for key in PER_STEP_OBJECT_KEYS},
                    "matched": [], "objects": [], "entities": [], "moving": [], "moving_matched": []})
                for key in PER_STEP_OBJECT_KEYS:
                    for k in range(steps):
                        acc[key][k].extend(errs[key][k])
                for key in ("matched", "objects", "entities", "moving", "moving_matched"):
                    acc[key] += errs[key]
            # The composite's parts are of the frame G drew (as trained), which the guard may have replaced.
            if need and "I_obj" in own[0]:
                parts = draw["parts"].setdefault(name, [])
                for i in range(need):
                    parts.append({key: np.stack([to_uint8(o[key][i].expand(3, -1, -1)) for o in own])
                                  for key in ("I_hat", "I_obj", "I_back", "I_synth")})
    report: dict[str, Any] = {
        "data": str(root), "split": cfg.split, "clips": len(ds),
        "protocol": {"start": clips.start, "stride": clips.stride, "context": clips.context,
                     "horizon": clips.horizon, "size": clips.size, "starts": clips.starts},
        "notes": {"mse": "mean per pixel of the squared error on [0, 1] (the paper's form)",
                  "psnr": f"dB, data range 1, capped at {PSNR_CAP:.0f}", "ssim": "torchmetrics, Gaussian 11, sigma 1.5",
                  "lpips": lpips_msg,
                  "sharpness": "gradient energy of the prediction over the truth's inside the moved objects' "
                               "true boxes (input frame and step), summed over clips; 1 = as sharp as the truth",
                  "stderr": "std / sqrt(clips), one clip per video in the paper's protocol"},
        "lpips_available": lpips_fn is not None, "models": {},
    }

    def frame_entry(key: str) -> dict[str, Any]:
        entry: dict[str, Any] = {}
        for metric in FRAME_METRICS:
            if values[key][metric]:
                entry[metric] = step_summary(torch.cat(values[key][metric]).double())
        if sharp[key]:
            entry["sharpness"] = sharpness_summary(sharp[key], sharp_truth)
        if "copy-last" in models and key != "copy-last" and values[key]["mse"]:
            entry["mse_vs_copy_last"] = ratio_summary(torch.cat(values[key]["mse"]),
                                                      torch.cat(values["copy-last"]["mse"]))
        return entry

    for name in models:
        entry = frame_entry(name)
        if name in objects:
            o = objects[name]
            entry["objects"] = {
                "matched": sum(o["matched"]), "objects": sum(o["objects"]),
                # Valid entities at the input frame; those matching no object are false (background, parts).
                "entities": sum(o["entities"]), "false_entities": sum(o["entities"]) - sum(o["matched"]),
                "moving": sum(o["moving"]), "moving_matched": sum(o["moving_matched"]),
                "centre_error_px": [list_summary(c) for c in o["centre"]],
                "motion": motion_summary(o["centre"], o["static"]),
                # The same of the objects moving by each step, and of those at rest there.
                **{f"motion_{group}": motion_summary(where_flag(o["centre"], o["moving_now"], want),
                                                     where_flag(o["static"], o["moving_now"], want))
                   for group, want in (("moving", True), ("resting", False))},
                "mask_iou": [list_summary(c) for c in o["iou"]],
                # How far D moved the false entities' centres from their input boxes (pixels), per step.
                "false_entity_move_px": [list_summary(c) for c in o["false_moves"]],
            }
        if name in guarded:  # model.fallback: never silent, and what it hides is reported beside it
            entry["guarded_steps"] = guarded[name]
            entry["as_trained"] = frame_entry(as_trained_name(name))
        report["models"][name] = entry
    return report, draw
