"""Video prediction metrics as the paper reports them (Table I), and the table itself.

Frame metrics, per predicted step k and per clip, then mean and standard error
(std / sqrt(N)) over the test clips (one clip per video in the paper's protocol):

- MSE: mean over C x H x W of the squared error on the [0, 1] scale (the paper's
  and OCVP's form, not the per-frame sum of OpenSTL or SlotFormer).
- PSNR (dB, data range 1, capped at 100 dB where a frame is reproduced exactly)
  and SSIM (Gaussian window 11, sigma 1.5), both torchmetrics.
- LPIPS: the ``lpips`` package, AlexNet, inputs in [0, 1] with ``normalize=True``
  (the authors passed [0, 1] without it, so their numbers are on another scale).
  Computed only when the AlexNet ImageNet weights are on this machine; else it
  is reported as unavailable, with the file that would enable it.

Sharpness, where the data has ground truth boxes: per step, the gradient energy (the sum
of squared forward differences, averaged over channels) of the prediction over that of
the true frame inside the boxes of the objects that moved (their true boxes at the input
frame and at the step: where an object went and what it left), summed over the clips
before dividing. 1 is as sharp as the truth; a blur or a smear is below it.

Object metrics, where the data has ground truth and the model predicts objects:
entities are matched one-to-one to the ground-truth objects of the input frame
(Hungarian on box IoU, pairs with IoU >= 0.5), then per step the distance in
pixels (model resolution) between the predicted box centre and the object's true
box centre, and the IoU of the predicted mask (pasted at the predicted box) with
the true mask.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Protocol

import numpy as np
import torch
from torch.utils.data import DataLoader

from opa.config import option
from opa.data.clips import ClipConfig, ClipDataset, collate_clips, gt_since
from opa.viz import to_uint8

PSNR_CAP = 100.0
LPIPS_ALEXNET = "alexnet-owt-7be5be79.pth"
FRAME_METRICS = ("mse", "psnr", "ssim", "lpips")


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


def copy_last(context: torch.Tensor, steps: int) -> torch.Tensor:
    """(B, K, 3, S, S): the input frame repeated K times."""
    return context[:, None].expand(-1, steps, -1, -1, -1)


def mse_per_step(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(B, K) mean per-pixel squared error on [0, 1] of (B, K, 3, H, W) frames."""
    return ((pred.float() - truth.float()) ** 2).mean(dim=(2, 3, 4))


def psnr_per_step(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(B, K) PSNR in dB (data range 1), capped at ``PSNR_CAP`` for an exact reproduction."""
    from torchmetrics.functional.image import peak_signal_noise_ratio

    b, k = pred.shape[:2]
    p = peak_signal_noise_ratio(pred.flatten(0, 1).float(), truth.flatten(0, 1).float(), data_range=1.0,
                                reduction="none", dim=(1, 2, 3))
    return p.clamp(max=PSNR_CAP).nan_to_num(PSNR_CAP).view(b, k)


def ssim_per_step(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(B, K) SSIM (torchmetrics' defaults: Gaussian window 11, sigma 1.5, data range 1)."""
    from torchmetrics.functional.image import structural_similarity_index_measure

    b, k = pred.shape[:2]
    s = structural_similarity_index_measure(pred.flatten(0, 1).float(), truth.flatten(0, 1).float(),
                                            data_range=1.0, reduction="none")
    return s.view(b, k)


def mean_and_stderr(values: torch.Tensor) -> tuple[float, float]:
    """Mean and standard error (sample std / sqrt(N)) of a 1-D tensor."""
    n = values.numel()
    mean = float(values.mean())
    return mean, (float(values.std(unbiased=True)) / math.sqrt(n) if n > 1 else float("nan"))


# ---- LPIPS --------------------------------------------------------------------------------

def lpips_weights_path() -> Path:
    """Where torchvision (and so ``lpips``) looks for the AlexNet ImageNet weights: the torch hub cache."""
    return Path(torch.hub.get_dir()) / "checkpoints" / LPIPS_ALEXNET


def load_lpips() -> tuple[Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None, str]:
    """LPIPS (AlexNet, ``normalize=True``) as ``fn(pred, truth) -> (N,)``, or None and the reason.

    Never downloads and never stands in another network: without the AlexNet file in
    the torch hub cache the metric is unavailable, and the message says where to put it.
    """
    path = lpips_weights_path()
    if not path.is_file():
        return None, (f"LPIPS unavailable: AlexNet weights {LPIPS_ALEXNET} not found at {path} "
                      f"(copy them there, or set TORCH_HOME to a folder whose hub/checkpoints holds them)")
    try:
        import lpips
    except ModuleNotFoundError:
        return None, "LPIPS unavailable: the lpips package is not installed (pip install lpips)"
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # lpips still passes torchvision's deprecated `pretrained=`
        net = lpips.LPIPS(net="alex", verbose=False).eval()

    @torch.no_grad()
    def fn(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
        return net(pred.float(), truth.float(), normalize=True).flatten()

    return fn, f"LPIPS: lpips AlexNet, normalize=True, backbone from {path}"


# ---- object metrics -----------------------------------------------------------------------

# An object whose centre moves more than this many pixels (at model resolution) over the horizon
# "moves": what the sharpness ratio's regions and the moving objects' count take.
MIN_MOTION = 0.5

def moved_objects(gt: dict[str, torch.Tensor], t0: int, t: int, min_motion: float = MIN_MOTION
                  ) -> torch.Tensor:
    """(B, O) bool: the objects visible at clip frames ``t0`` and ``t`` whose centre moved more than
    ``min_motion`` px between them."""
    boxes = gt["boxes"].float()
    centre = (boxes[..., :2] + boxes[..., 2:]) / 2
    return (gt["visible"][:, t0] & gt["visible"][:, t] & gt["valid"]
            & (torch.linalg.vector_norm(centre[:, t] - centre[:, t0], dim=-1) > min_motion))


def _box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    from torchvision.ops import box_iou

    return box_iou(a.float(), b.float())


def match_objects(entity_boxes: torch.Tensor, entity_valid: torch.Tensor, gt_boxes: torch.Tensor,
                  gt_visible: torch.Tensor, min_iou: float = 0.5) -> list[tuple[int, int]]:
    """One-to-one (entity, object) pairs at the input frame: Hungarian on box IoU, IoU >= ``min_iou``."""
    from scipy.optimize import linear_sum_assignment

    ents = torch.nonzero(entity_valid).flatten()
    objs = torch.nonzero(gt_visible).flatten()
    if len(ents) == 0 or len(objs) == 0:
        return []
    iou = _box_iou(entity_boxes[ents], gt_boxes[objs]).cpu().numpy()
    rows, cols = linear_sum_assignment(-iou)
    return [(int(ents[r]), int(objs[c])) for r, c in zip(rows, cols) if iou[r, c] >= min_iou]


PER_STEP_OBJECT_KEYS = ("centre", "static", "iou", "false_moves", "moving_now")


def object_errors(outs: list[dict[str, Any]], gt: dict[str, torch.Tensor], context: int, size: int
                  ) -> dict[str, list[list[float]]]:
    """Per step, the centre errors (pixels) and mask IoUs of the matched objects of a batch.

    ``static`` holds, for the same objects, the error of holding each box where it was found
    at the input frame: what D's motion has to beat. ``moving`` counts the objects whose centre
    has moved more than MIN_MOTION px by the last step, ``moving_matched`` those of them an
    entity matched: an object no entity found is copied, however well D moves the others.
    ``moving_now``, beside ``centre`` and ``static``, says whether each of those objects' centre has moved more
    than MIN_MOTION px by that step: what D gains on the objects that fall, and what it costs on those that stay.
    ``false_moves`` holds, per step, how far (pixels) each false entity's centre -- an entity that matched no
    object (background, a part, a shadow) -- moved from its input box: it is drawn where D puts it.
    """
    from opa.model.boxes import cxcywh_to_xyxy

    steps = len(outs)
    centre: list[list[float]] = [[] for _ in range(steps)]
    static: list[list[float]] = [[] for _ in range(steps)]
    iou: list[list[float]] = [[] for _ in range(steps)]
    false_moves: list[list[float]] = [[] for _ in range(steps)]
    moving_now: list[list[bool]] = [[] for _ in range(steps)]
    matched, total, entities, moving, moving_matched = 0, 0, 0, 0, 0
    t0 = context - 1
    moved_by = [moved_objects(gt, t0, t0 + 1 + k) for k in range(steps)]  # (B, O) per step
    moved = moved_by[-1]
    for b in range(gt["boxes"].shape[0]):
        vis0 = gt["visible"][b, t0] & gt["valid"][b]
        inp = cxcywh_to_xyxy(outs[0]["boxes_in"][b].float(), size)
        pairs = match_objects(inp, outs[0]["valid"][b], gt["boxes"][b, t0], vis0)
        matched += len(pairs)
        total += int(vis0.sum())
        moving += int(moved[b].sum())
        moving_matched += sum(1 for _, o in pairs if bool(moved[b, o]))
        entities += int(outs[0]["valid"][b].sum())
        paired = {e for e, _ in pairs}
        false = [e for e in torch.nonzero(outs[0]["valid"][b]).flatten().tolist() if e not in paired]
        for k, out in enumerate(outs):
            t = t0 + 1 + k
            for e in false:  # how far D moves what is not an object: every pixel of it is drawn where it goes
                shift = (out["boxes"][b, e, :2].float() - outs[0]["boxes_in"][b, e, :2].float()) * size
                false_moves[k].append(float(torch.linalg.vector_norm(shift)))
            for e, o in pairs:
                if not bool(gt["visible"][b, t, o]):
                    continue
                box = out["boxes"][b, e].float()
                true = gt["boxes"][b, t, o].float()
                tc = torch.stack([(true[0] + true[2]) / 2, (true[1] + true[3]) / 2])
                centre[k].append(float(torch.linalg.vector_norm(box[:2] * size - tc)))
                held = outs[0]["boxes_in"][b, e].float()
                static[k].append(float(torch.linalg.vector_norm(held[:2] * size - tc)))
                moving_now[k].append(bool(moved_by[k][b, o]))
                if "masks" in gt:
                    m = out["M_dyn"][b, e, 0] > 0.5  # G's paste of the entity's mask at its predicted box
                    g = gt["masks"][b, t, o].bool()
                    union = (m | g).sum()
                    iou[k].append(float((m & g).sum() / union) if union > 0 else 0.0)
    return {"centre": centre, "static": static, "iou": iou, "false_moves": false_moves, "moving_now": moving_now,
            "matched": [matched],
            "objects": [total], "entities": [entities], "moving": [moving], "moving_matched": [moving_matched]}


# ---- sharpness ----------------------------------------------------------------------------

def moved_regions(gt: dict[str, torch.Tensor], context: int, steps: int, size: int,
                  min_motion: float = MIN_MOTION) -> torch.Tensor:
    """(B, K, H, W) bool: per predicted step, the union of the true boxes (at the input frame and at the
    step) of the objects whose centre has moved more than ``min_motion`` px since the input frame."""
    boxes = gt["boxes"].float()
    b = boxes.shape[0]
    t0 = context - 1
    region = torch.zeros(b, steps, size, size, dtype=torch.bool)
    for k in range(steps):
        t = t0 + 1 + k
        for i, o in torch.nonzero(moved_objects(gt, t0, t, min_motion)).tolist():
            for box in (boxes[i, t0, o], boxes[i, t, o]):
                x0, y0 = (int(v) for v in box[:2].floor().clamp(0, size).tolist())
                x1, y1 = (int(v) for v in box[2:].ceil().clamp(0, size).tolist())
                region[i, k, y0:y1, x0:x1] = True
    return region


def gradient_energy(frames: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
    """(B, K): the sum over ``region`` (B, K, H, W) of |dI/dx|^2 + |dI/dy|^2 (forward differences, the
    channels' mean) of ``frames`` (B, K, 3, H, W)."""
    f = frames.float()
    energy = torch.zeros(f.shape[:2] + f.shape[-2:])
    energy[..., :, :-1] += ((f[..., :, 1:] - f[..., :, :-1]) ** 2).mean(2)
    energy[..., :-1, :] += ((f[..., 1:, :] - f[..., :-1, :]) ** 2).mean(2)
    return (energy * region).sum((-2, -1))


def sharpness_summary(pred: list[torch.Tensor], truth: list[torch.Tensor]) -> dict[str, Any]:
    """Per step and over all steps, the summed gradient energy of the predictions over the truth's."""
    p, t = torch.cat(pred).double(), torch.cat(truth).double()
    ratio = lambda a, b: float(a / b) if b > 0 else None  # noqa: E731
    return {"per_step": [ratio(p[:, k].sum(), t[:, k].sum()) for k in range(p.shape[1])],
            "mean": ratio(p.sum(), t.sum()), "clips": int((t.sum(1) > 0).sum())}


# ---- the evaluation -----------------------------------------------------------------------

def _summary(values: torch.Tensor) -> dict[str, Any]:
    """(N, K) per-clip values -> per step and mean-over-steps, each mean and standard error."""
    per_step = [mean_and_stderr(values[:, k]) for k in range(values.shape[1])]
    mean, se = mean_and_stderr(values.mean(1))
    return {"per_step": [{"mean": a, "stderr": b} for a, b in per_step], "mean": mean, "stderr": se}


def ratio_summary(model: torch.Tensor, base: torch.Tensor) -> dict[str, Any]:
    """A model's MSE over a baseline's on the same clips, (N, K) each: per step and over the steps, the
    ratio of the means R = mean(m) / mean(c) with its standard error paired by clip (the ratio estimator's
    delta method: std(m_i - R c_i) / (sqrt(N) mean(c))), so whether a model is below copy-last is read
    against the spread of the clips both were scored on, not of each alone."""
    def one(m: torch.Tensor, c: torch.Tensor) -> dict[str, float | None]:
        cm = float(c.mean())
        if cm <= 0:
            return {"ratio": None, "stderr": None}
        r = float(m.mean()) / cm
        se = float((m - r * c).std(unbiased=True)) / (math.sqrt(m.numel()) * cm) if m.numel() > 1 else float("nan")
        return {"ratio": r, "stderr": se}

    model, base = model.double(), base.double()
    return {"per_step": [one(model[:, k], base[:, k]) for k in range(model.shape[1])],
            **one(model.mean(1), base.mean(1))}


def _where(values: list[list[float]], flags: list[list[bool]], want: bool) -> list[list[float]]:
    """Per step, the values whose flag is ``want``."""
    return [[v for v, f in zip(vs, fs) if f == want] for vs, fs in zip(values, flags)]


def _list_summary(values: list[float]) -> dict[str, Any]:
    if not values:
        return {"mean": None, "stderr": None, "n": 0}
    m, se = mean_and_stderr(torch.tensor(values, dtype=torch.float64))
    return {"mean": m, "stderr": se, "n": len(values)}


def motion_summary(centre: list[list[float]], static: list[list[float]]) -> dict[str, Any]:
    """Per step and over all steps: the mean and mean square of the centre errors (px) of a model's
    matched objects, the same for holding their boxes still, and the ratio of the mean squares
    (below 1: D's motion is worth more than not moving)."""
    def one(c: list[float], s: list[float]) -> dict[str, Any]:
        if not c:
            return {"n": 0, "mean": None, "ms": None, "static_mean": None, "static_ms": None, "ms_ratio": None}
        ct, st = torch.tensor(c, dtype=torch.float64), torch.tensor(s, dtype=torch.float64)
        ms, sms = float((ct ** 2).mean()), float((st ** 2).mean())
        return {"n": len(c), "mean": float(ct.mean()), "ms": ms, "static_mean": float(st.mean()),
                "static_ms": sms, "ms_ratio": ms / sms if sms > 0 else None}

    return {"per_step": [one(c, s) for c, s in zip(centre, static)],
            "all": one([x for c in centre for x in c], [x for s in static for x in s])}



@torch.no_grad()
def evaluate(models: dict[str, Model], root: str | Path, cfg: EvalConfig | None = None,
             log: Callable[[str], None] = print) -> tuple[dict[str, Any], dict[str, Any]]:
    """Every model on the same clips of ``cfg.split``: the report (JSON-able) and drawings.

    ``models`` maps a name to anything with ``rollout(image, steps, gt)`` returning per
    step a dict with ``I_hat`` (and, for object-centric models, ``boxes_in``, ``boxes``,
    ``masks``, ``valid``). The drawings are, per model, the predicted frames of the first
    ``cfg.samples`` clips (``frames``: (n, T, H, W, 3) uint8, truth under ``"truth"``) and,
    for object-centric models, the parts of the composite (``parts``).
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
    values: dict[str, dict[str, list[torch.Tensor]]] = {n: {m: [] for m in FRAME_METRICS} for n in models}
    objects: dict[str, dict[str, list]] = {}
    sharp: dict[str, list[torch.Tensor]] = {n: [] for n in models}
    sharp_truth: list[torch.Tensor] = []
    draw: dict[str, Any] = {"truth": [], "frames": {n: [] for n in models}, "parts": {}}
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
            outs = (model.rollout(context, steps, seen, history=frames[:, :c0]) if history
                    else model.rollout(context, steps, seen))
            pred = torch.stack([o["I_hat"] for o in outs], 1).float().clamp(0, 1)
            v = values[name]
            v["mse"].append(mse_per_step(pred, truth))
            v["psnr"].append(psnr_per_step(pred, truth))
            v["ssim"].append(ssim_per_step(pred, truth))
            if lpips_fn is not None:
                v["lpips"].append(lpips_fn(pred.flatten(0, 1), truth.flatten(0, 1)).view(pred.shape[:2]))
            if region is not None:
                sharp[name].append(gradient_energy(pred, region))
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
            if need:
                draw["frames"][name].extend(
                    np.stack([to_uint8(context[i])] + [to_uint8(p) for p in pred[i]]) for i in range(need))
                if "I_obj" in outs[0]:
                    parts = draw["parts"].setdefault(name, [])
                    for i in range(need):
                        parts.append({key: np.stack([to_uint8(o[key][i].expand(3, -1, -1)) for o in outs])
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
    for name in models:
        entry: dict[str, Any] = {}
        for metric in FRAME_METRICS:
            if values[name][metric]:
                entry[metric] = _summary(torch.cat(values[name][metric]).double())
        if sharp[name]:
            entry["sharpness"] = sharpness_summary(sharp[name], sharp_truth)
        if "copy-last" in models and name != "copy-last" and values[name]["mse"]:
            entry["mse_vs_copy_last"] = ratio_summary(torch.cat(values[name]["mse"]),
                                                      torch.cat(values["copy-last"]["mse"]))
        if name in objects:
            o = objects[name]
            entry["objects"] = {
                "matched": sum(o["matched"]), "objects": sum(o["objects"]),
                # Valid entities at the input frame; those matching no object are false (background, parts).
                "entities": sum(o["entities"]), "false_entities": sum(o["entities"]) - sum(o["matched"]),
                "moving": sum(o["moving"]), "moving_matched": sum(o["moving_matched"]),
                "centre_error_px": [_list_summary(c) for c in o["centre"]],
                "motion": motion_summary(o["centre"], o["static"]),
                # The same of the objects moving by each step, and of those at rest there.
                **{f"motion_{group}": motion_summary(_where(o["centre"], o["moving_now"], want),
                                                     _where(o["static"], o["moving_now"], want))
                   for group, want in (("moving", True), ("resting", False))},
                "mask_iou": [_list_summary(c) for c in o["iou"]],
                # How far D moved the false entities' centres from their input boxes (pixels), per step.
                "false_entity_move_px": [_list_summary(c) for c in o["false_moves"]],
            }
        steps_copied = getattr(models[name], "fallback_steps", lambda: [])()
        if steps_copied:  # model.fallback: never silent
            entry["fallback_steps"] = steps_copied
        scales = getattr(models[name], "motion_scales", lambda k: [])(clips.horizon)
        if scales:  # model.fit_motion: likewise
            entry["motion_scales"] = scales
        report["models"][name] = entry
    return report, draw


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


def metric_rows(report: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the Table I layout: model, metric, each step and the mean as mean ± stderr."""
    models = report["models"]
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
    for n, v in models.items():
        if v.get("fallback_steps"):
            lines.append(f"{n}: step(s) {', '.join(map(str, v['fallback_steps']))} are the input frame "
                         f"(model.fallback: its validation MSE there was above copy-last's)")
        if v.get("motion_scales"):
            lines.append(f"{n}: each step's motion is D's scaled by {', '.join(f'{x:g}' for x in v['motion_scales'])} "
                         f"(model.fit_motion: the scales of least validation MSE)")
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
