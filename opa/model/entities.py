"""Entities: the tracked state x = (cx, cy, w, h), p = (f, m) of the N objects a rollout follows.

How they are made from what a source gives: the segmenter's detections (:func:`select_entities`, the top N
by score), the ground truth's objects in fixed slots (:func:`gt_slots`, the oracle's), or the objects a
stage-1 cache stores (:class:`FrameObjects`, :func:`cached_slots`); and their velocity, the motion observed
between two context frames (:func:`observe_velocity`).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import torch
import torch.nn.functional as F

from opa.model.association import associate
from opa.model.boxes import xyxy_to_cxcywh
from opa.segmenter.model import Detections


@dataclass
class Entities:
    """The tracked state of N entities per image: x (normalised cxcywh) and p = (f, m)."""

    boxes: torch.Tensor  # (B, N, 4)
    feats: torch.Tensor  # (B, N, C, P, P)
    masks: torch.Tensor  # (B, N, P, P) probabilities
    valid: torch.Tensor  # (B, N) bool
    scores: torch.Tensor  # (B, N)
    velocity: torch.Tensor | None = None  # (B, N, 2) centres' last motion; None at the input frame (at rest)
    # (B, N, R, R): the masks G draws, at generator.mask_size when it is not P; None: ``masks``.
    shapes: torch.Tensor | None = None
    # (B, N, 2): the centres' motion since the frame before as the flow measured it (model.movers, normalised);
    # None: not measured (NaN rows: likewise).
    seen: torch.Tensor | None = None

    @property
    def drawn(self) -> torch.Tensor:
        """The masks G pastes at the boxes: ``shapes`` where kept, else the patch masks."""
        return self.masks if self.shapes is None else self.shapes


@dataclass
class FrameObjects:
    """The objects of every clip frame as a stage-1 cache stores them, batched (see opa.training.cache).

    Either the segmenter's detections of each frame (``opa``) or the ground-truth objects
    in a fixed slot per object (``opa-oracle``), with their patches computed once.
    """

    boxes: torch.Tensor  # (B, T, D, 4) xyxy pixels
    scores: torch.Tensor  # (B, T, D); for ground truth 1 where the object is visible
    masks: torch.Tensor  # (B, T, D, R, R) probabilities, R = max(patch, generator.mask_size)
    feats: torch.Tensor  # (B, T, D, C, P, P)
    count: torch.Tensor  # (B, T) slots in use
    # model.movers: (B, T, D, 2) px since the frame before as the flow measured it, and (B, T, D) the rows found
    # by their motion (opa.model.movers); None without.
    motion: torch.Tensor | None = None
    by_motion: torch.Tensor | None = None

    def since(self, t: int) -> "FrameObjects":
        """The objects of clip frames t, t+1, ... (the input frame on, for clips with earlier context frames)."""
        return FrameObjects(self.boxes[:, t:], self.scores[:, t:], self.masks[:, t:], self.feats[:, t:],
                            self.count[:, t:], None if self.motion is None else self.motion[:, t:],
                            None if self.by_motion is None else self.by_motion[:, t:])

    def detections(self, t: int) -> list[Detections]:
        """Clip frame ``t``'s objects as the segmenter's :class:`Detections`, one per clip; features as stored
        (float16 from a cache: the consumers convert the rows they take, not every slot)."""
        return [Detections(boxes=self.boxes[b, t, :n], scores=self.scores[b, t, :n], masks=self.masks[b, t, :n],
                           features=self.feats[b, t, :n],
                           motion=None if self.motion is None else self.motion[b, t, :n],
                           by_motion=None if self.by_motion is None else self.by_motion[b, t, :n])
                for b, n in enumerate(self.count[:, t].tolist())]


def patch_mask(masks28: torch.Tensor, size: int) -> torch.Tensor:
    """Mask R-CNN's 28 x 28 masks at the patch resolution (the authors resized them to 14)."""
    if masks28.shape[-1] == size:
        return masks28
    return F.interpolate(masks28[:, None], size=(size, size), mode="bilinear", align_corners=False)[:, 0]


def select_entities(dets: Sequence[Detections], n: int, image_size: int, patch: int, min_score: float = 0.0,
                    shape: int = 0) -> Entities:
    """The top ``n`` detections of each image by score, padded with invalid entities.

    Detections scoring below ``min_score`` become invalid entities too (an image may have none:
    G then copies it as it is). ``shape`` > 0 and not ``patch``: the masks are also kept at that
    resolution as the entities' ``shapes`` (what G draws, generator.mask_size).
    """
    b = len(dets)
    ref = dets[0].features
    c = ref.shape[1]
    # float32 whatever the segmenter ran in: under bf16 autocast its outputs are bfloat16, whose
    # 8-bit mantissa would put box centres on a ~0.4 px grid at 112 px and round D's motion to it.
    boxes = ref.new_zeros(b, n, 4, dtype=torch.float32)
    boxes[..., 2:] = 0.1  # padding: a small box, never drawn (valid is False)
    feats = ref.new_zeros(b, n, c, patch, patch, dtype=torch.float32)
    masks = ref.new_zeros(b, n, patch, patch, dtype=torch.float32)
    shapes = ref.new_zeros(b, n, shape, shape, dtype=torch.float32) if shape and shape != patch else None
    valid = torch.zeros(b, n, dtype=torch.bool, device=ref.device)
    scores = ref.new_zeros(b, n, dtype=torch.float32)
    seen = None
    if any(d.motion is not None for d in dets):
        seen = torch.full((b, n, 2), float("nan"), device=ref.device)
    for i, d in enumerate(dets):
        order = torch.argsort(d.scores.detach(), descending=True)[:n]
        k = len(order)
        if k == 0:
            continue
        boxes[i, :k] = xyxy_to_cxcywh(d.boxes[order].float(), image_size)
        feats[i, :k] = d.features[order].float()
        masks[i, :k] = patch_mask(d.masks[order], patch).float()
        if shapes is not None:
            shapes[i, :k] = patch_mask(d.masks[order], shape).float()
        valid[i, :k] = d.scores[order].detach() >= min_score
        scores[i, :k] = d.scores[order].detach().float()
        if seen is not None and d.motion is not None:
            seen[i, :k] = d.motion[order].float().to(ref.device) / image_size
    return Entities(boxes, feats, masks, valid, scores, shapes=shapes, seen=seen)


def largest_visible(gt: dict[str, torch.Tensor], t: int, n: int) -> torch.Tensor:
    """(B, n) indices of clip frame ``t``'s visible ground-truth objects, largest box first; -1 pads.

    How the annotated baselines choose a fixed number of objects from a batch's ``gt``.
    """
    boxes = gt["boxes"][:, t].float()
    vis = gt["visible"][:, t] & gt["valid"]
    area = ((boxes[..., 2] - boxes[..., 0]) * (boxes[..., 3] - boxes[..., 1])).masked_fill(~vis, -1.0)
    top = torch.argsort(area, dim=1, descending=True)[:, :n]
    order = torch.where(torch.gather(vis, 1, top), top, torch.full_like(top, -1))
    if order.shape[1] < n:
        order = torch.cat([order, order.new_full((order.shape[0], n - order.shape[1]), -1)], 1)
    return order


def take(values: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    """Rows ``order`` (B, N; -1 reads row 0) of per-object ``values`` (B, O, ...): (B, N, ...)."""
    return values[torch.arange(values.shape[0], device=values.device)[:, None], order.clamp(min=0)]


def slot_boxes(boxes: torch.Tensor, visible: torch.Tensor, order: torch.Tensor, image_size: int
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Objects ``order`` of (B, O, 4) xyxy ``boxes`` as normalised cxcywh entity boxes, and which are visible;
    an empty or hidden slot gets a small placeholder box (never drawn: it is not valid)."""
    vis = take(visible, order) & (order >= 0)
    cxcywh = xyxy_to_cxcywh(take(boxes, order), image_size)
    return torch.where(vis[..., None], cxcywh, cxcywh.new_tensor([0.5, 0.5, 0.1, 0.1])), vis


def gt_slots(gt: dict[str, torch.Tensor], t: int, n: int, image_size: int, order: torch.Tensor | None = None
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Ground-truth objects of clip frame ``t`` as N entity slots: normalised cxcywh boxes, masks, visible, order.

    ``order`` (B, N) picks the objects (-1: an empty slot); when not given it is the
    frame's visible objects, largest first. ``gt`` is a clip batch's ``gt`` (see
    :class:`opa.data.clips.ClipDataset`): boxes (B, T, O, 4) xyxy pixels, masks
    (B, T, O, S, S), visible (B, T, O), valid (B, O).
    """
    boxes, masks = gt["boxes"][:, t].float(), gt["masks"][:, t].float()
    vis = gt["visible"][:, t] & gt["valid"]
    if order is None:
        order = largest_visible(gt, t, n)
    cxcywh, sel_vis = slot_boxes(boxes, vis, order, image_size)
    return cxcywh, take(masks, order), sel_vis, order


def cached_slots(objects: FrameObjects, t: int, order: torch.Tensor, image_size: int, patch: int, shape: int = 0
                 ) -> Entities:
    """Entities from fixed object slots ``order`` (B, N; -1 empty) of cached frame ``t`` (the oracle's):
    patch masks at ``patch``, and with ``shape`` also at that resolution (select_entities' ``shapes``)."""
    boxes, vis = slot_boxes(objects.boxes[:, t].float(), objects.scores[:, t] > 0, order, image_size)
    feats = take(objects.feats[:, t], order).float() * vis[..., None, None, None]
    stored = take(objects.masks[:, t], order).float() * vis[..., None, None]
    b, n = order.shape
    masks = patch_mask(stored.flatten(0, 1), patch).view(b, n, patch, patch)
    shapes = patch_mask(stored.flatten(0, 1), shape).view(b, n, shape, shape) if shape else None
    return Entities(boxes, feats, masks, vis, vis.float(), shapes=shapes)


def observe_velocity(state: Entities, earlier: Entities, gate: float | None, paired: bool = False) -> Entities:
    """``state`` with each entity's centre motion since the context frame before: x^t - x^{t-1}.

    ``paired`` entities (the oracle's) are the same objects in both frames; otherwise they are
    associated one to one by centroid (Hungarian, no pair farther apart than ``gate``). An entity
    with no partner starts at rest.
    """
    motion = state.boxes[..., :2] - earlier.boxes[..., :2]
    if paired:
        velocity = torch.where((state.valid & earlier.valid)[..., None], motion, torch.zeros_like(motion))
    else:
        velocity = torch.zeros_like(motion)
        for i in range(state.boxes.shape[0]):
            kept = torch.nonzero(earlier.valid[i]).flatten()
            idx = associate(state.boxes[i, :, :2], state.valid[i], earlier.boxes[i, kept, :2], "hungarian", gate)
            ok = idx >= 0
            velocity[i, ok] = state.boxes[i, ok, :2] - earlier.boxes[i, kept[idx[ok]], :2]
    return replace(state, velocity=velocity.detach().float())


def measured(state: Entities) -> Entities:
    """model.movers: each entity starts with the motion the flow measured (``state.seen``), in place of
    :func:`observe_velocity`'s association with the frame before (padding slots at rest)."""
    assert state.seen is not None, "model.movers: the entities carry no measured motion"
    return replace(state, velocity=torch.nan_to_num(state.seen, nan=0.0).detach().float())
