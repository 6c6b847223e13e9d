"""Object metrics and sharpness, where the data has ground truth boxes.

Object metrics, where the model predicts objects: entities are matched
one-to-one to the ground-truth objects of the input frame (Hungarian on box
IoU, pairs with IoU >= 0.5), then per step the distance in pixels (model
resolution) between the predicted box centre and the object's true box centre,
and the IoU of the predicted mask (pasted at the predicted box) with the true
mask; ``motion_summary`` sets the centre errors beside those of holding every
box still.

Sharpness: per step, the gradient energy (the sum of squared forward
differences, averaged over channels) of the prediction over that of the true
frame inside the boxes of the objects that moved (their true boxes at the input
frame and at the step: where an object went and what it left), summed over the
clips before dividing. 1 is as sharp as the truth; a blur or a smear is below it.
"""
from __future__ import annotations

from typing import Any

import torch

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


def where_flag(values: list[list[float]], flags: list[list[bool]], want: bool) -> list[list[float]]:
    """Per step, the values whose flag is ``want``."""
    return [[v for v, f in zip(vs, fs) if f == want] for vs, fs in zip(values, flags)]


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
