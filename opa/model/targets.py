"""L_con's targets x_seg, p_seg on a future frame (paper, Eq. 2): which of its objects each entity is taught.

A target function ``targets_at(k, predicted)`` gives, for the entities D predicted at step k, the
``boxes``, ``masks``, ``feats`` (none where D carries the features) and ``matched`` of real frame k.
The segmenter's detections are associated with the entities by box centroid (:func:`associated`; the
authors': each entity its nearest detection); ``model.targets`` says which boxes they are associated
with (:func:`tracked`), and with ``model.camera`` the search happens in the image while D works in
the input frame's coordinates (:func:`in_camera`). The oracle's targets are the same ground-truth objects
(:func:`same_objects`).
"""
from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Callable, Sequence

import torch

from opa.motion import camera
from opa.model.association import associate
from opa.model.boxes import xyxy_to_cxcywh
from opa.model.entities import Entities, patch_mask
from opa.segmenter.model import Detections

if TYPE_CHECKING:
    from opa.model.config import ModelConfig

Targets = Callable[[int, Entities], dict[str, torch.Tensor]]


def associated(dets: Sequence[Detections], pred: Entities, cfg: "ModelConfig") -> dict[str, torch.Tensor]:
    """x_seg, p_seg of a real future frame's detections (one per image), associated with the predicted
    entities by model.association."""
    p = cfg.dynamics.patch_size
    size = cfg.segmenter.image_size
    # Targets are data, in float32 even where D ran under bf16 autocast (precision: bf16-mixed).
    t_boxes = torch.zeros_like(pred.boxes, dtype=torch.float32)
    # D predicts no features: no feature targets
    t_feats = None if cfg.dynamics.features == "carry" else torch.zeros_like(pred.feats, dtype=torch.float32)
    t_masks = torch.zeros_like(pred.masks, dtype=torch.float32)
    matched = torch.zeros_like(pred.valid)
    for i, d in enumerate(dets):
        det_boxes = xyxy_to_cxcywh(d.boxes.float(), size)
        idx = associate(pred.boxes[i, :, :2], pred.valid[i], det_boxes[:, :2], cfg.association,
                        cfg.gate if cfg.association == "hungarian" else None)
        ok = idx >= 0
        if ok.any():
            j = idx[ok]
            t_boxes[i, ok] = det_boxes[j]
            if t_feats is not None:
                t_feats[i, ok] = d.features[j].detach().float()
            t_masks[i, ok] = patch_mask(d.masks[j].detach(), p).float()
            matched[i, ok] = True
    out = {"boxes": t_boxes, "masks": t_masks, "matched": matched}
    return out if t_feats is None else {**out, "feats": t_feats}


def same_objects(objects_at: Callable[[int], Entities]) -> Targets:
    """The oracle's targets: at step k the tracked objects' own ground truth, ``objects_at(k)`` (the entity
    slots of the input frame, so no association)."""
    def targets_at(k: int, pred: Entities) -> dict[str, torch.Tensor]:
        ent = objects_at(k)
        return {"boxes": ent.boxes, "feats": ent.feats, "masks": ent.masks, "matched": ent.valid}
    return targets_at


def tracked(found_at: Targets, start: Entities, rule: str) -> Targets:
    """``found_at`` (detections associated with the entities it is given) as model.targets (``rule``) says:
    with D's predicted entities (predicted), or with the entities where their targets were a step before,
    starting from ``start``, the input frame's (tracked), or there moved on by their last step's motion
    (extrapolated); an entity whose object was not found keeps its last box. Steps must come in order 1, 2, ..."""
    if rule == "predicted":
        return found_at
    last = start.boxes.detach().float()
    before = last  # the boxes a step before ``last``: their difference is the velocity extrapolated

    def targets_at(k: int, pred: Entities) -> dict[str, torch.Tensor]:
        nonlocal last, before
        ref = last
        if rule == "extrapolated":
            ref = torch.cat([2 * last[..., :2] - before[..., :2], last[..., 2:]], -1)
        tgt = found_at(k, replace(pred, boxes=ref))
        # An object not found keeps its last box and, from there, no velocity: a lost target is not sent on.
        before, last = last, torch.where(tgt["matched"][..., None], tgt["boxes"].float(), last)
        return tgt
    return targets_at


def in_camera(targets_at: Targets, cams: Sequence[torch.Tensor] | None, image_size: int) -> Targets:
    """``targets_at`` (found in the images) for entities in the input frame's coordinates (model.camera):
    the entities moved by H^k to find frame k's targets, whose boxes are moved back by H^-k; their image
    boxes stay as ``image_boxes`` (L_pred's u is pasted there)."""
    if cams is None:
        return targets_at

    def moved(k: int, pred: Entities) -> dict[str, torch.Tensor]:
        h = cams[k - 1]
        tgt = dict(targets_at(k, replace(pred, boxes=camera.warp_boxes(pred.boxes, h, image_size))))
        tgt["image_boxes"] = tgt["boxes"]
        tgt["boxes"] = camera.warp_boxes(tgt["boxes"], torch.linalg.inv(h.float()), image_size)
        return tgt
    return moved
