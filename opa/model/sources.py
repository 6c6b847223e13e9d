"""Where a rollout's entities and L_con's targets come from: one :class:`EntitySource` per source.

- :class:`Detected`: the segmenter's detections (the paper's OPA): the input frame's top N are the
  entities, the future frames' detections, associated with them, the targets (opa.model.targets).
- :class:`Movers` (``model.movers``): those detections joined by what the flow saw move between the
  last two context frames, each entity starting with the motion the flow measured.
- :class:`GroundTruth` (``opa-oracle``): the ground-truth objects of the input frame (boxes and masks,
  features by the segmenter's RoIAlign at the boxes), and as targets the same objects' ground truth:
  the upper bound that needs annotations, as CVP is in the paper.

Each gives the input frame's entities (:class:`Start`: with the velocity observed from the context frame
before and, with ``model.camera``, the camera's motion between them) from real frames or from a stage-1
cache's objects, and the target function of the frames that follow.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Sequence

import torch

from opa.motion import camera
from opa.model import movers as movers_lib
from opa.model.boxes import box_cover, crop, cxcywh_to_xyxy
from opa.model.entities import (Entities, FrameObjects, cached_slots, gt_slots, largest_visible, measured,
                                observe_velocity, select_entities)
from opa.model.targets import Targets, associated, in_camera, same_objects, tracked
from opa.segmenter.model import Detections

if TYPE_CHECKING:
    from opa.model.opa import OPA


@dataclass
class Start:
    """The input frame's entities, the camera's motion H since the context frame before (model.camera; None:
    still or no such frame) and, for the oracle, which ground-truth object each entity slot holds."""

    state: Entities
    hom: torch.Tensor | None = None
    order: torch.Tensor | None = None


class EntitySource:
    """The interface: the input frame's entities (:meth:`observe`, :meth:`observe_training`,
    :meth:`observe_cached`) and the targets of the frames after it (:meth:`targets`, :meth:`cached_targets`)."""

    def __init__(self, model: "OPA"):
        self.model = model
        self.cfg = model.cfg

    def observe(self, image: torch.Tensor, history: torch.Tensor | None, gt: dict[str, torch.Tensor] | None
                ) -> Start:
        """The entities of ``image`` (B, 3, S, S) for a rollout; ``history`` (B, C-1, 3, S, S) the context frames
        before it, oldest first; ``gt`` the clip's ground truth (its frame C-1 the input)."""
        raise NotImplementedError

    def observe_training(self, frames: torch.Tensor, context: int, labels: list[dict[str, torch.Tensor]] | None,
                         gt: dict[str, torch.Tensor] | None) -> tuple[Start, dict[str, torch.Tensor]]:
        """The entities of clip frame ``context`` - 1 for a joint step, and L_seg on its pseudo ``labels`` (none:
        the segmenter does not learn, {})."""
        raise NotImplementedError

    def targets(self, frames: torch.Tensor, context: int, start: Start, cams: list[torch.Tensor] | None,
                gt: dict[str, torch.Tensor] | None) -> Targets:
        """``targets_at(k, predicted)`` on the real clip frames after the input."""
        raise NotImplementedError

    def observe_cached(self, objects: FrameObjects, context: int, frames: torch.Tensor | None) -> Start:
        """The entities of cached frame ``context`` - 1, as :meth:`observe` would make them from the frames;
        ``frames`` (the clip's) only give the camera's motion (model.camera)."""
        raise NotImplementedError

    def cached_targets(self, objects: FrameObjects, start: Start, cams: list[torch.Tensor] | None) -> Targets:
        """``targets_at(k, predicted)`` from cached frame k's objects (``objects`` from the input frame on)."""
        raise NotImplementedError

    # ---- shared: the motion seen between the last two context frames ----

    def begin(self, state: Entities, earlier: Entities, before: torch.Tensor, image: torch.Tensor,
              order: torch.Tensor | None = None) -> Start:
        """The input frame's entities with their observed velocity from the context frame ``before`` (entities
        ``earlier``), and with model.camera the camera's motion H from ``before`` to ``image``, taken out of
        that velocity first."""
        hom = None
        if self.cfg.camera != "still":
            hom = self.camera_motion(before, image, [state, earlier])
            earlier = replace(earlier, boxes=camera.warp_boxes(earlier.boxes, hom, self.model.image_size))
        return Start(observe_velocity(state, earlier, self.cfg.velocity_gate, paired=order is not None), hom, order)

    def camera_motion(self, before: torch.Tensor, image: torch.Tensor, entities: Sequence[Entities]) -> torch.Tensor:
        """H (B, 3, 3, float32) from ``before`` to ``image`` (B, 3, S, S): the background's motion (model.camera)
        from the flow of the pixels outside every valid box of ``entities`` (2 px margin)."""
        s = self.model.image_size
        covered = torch.zeros(image.shape[0], s, s, dtype=torch.bool)
        for ent in entities:
            covered |= box_cover(ent.boxes.detach().cpu(), ent.valid.cpu(), s, margin=2)
        return camera.fit_frames(before, image, ~covered, self.cfg.camera).to(image.device)

    def _cached_start(self, state: Entities, earlier: Entities | None, frames: torch.Tensor | None, t: int,
                      order: torch.Tensor | None = None) -> Start:
        if earlier is None:
            return Start(state, order=order)
        if self.cfg.camera != "still" and frames is None:
            raise ValueError("model.camera needs the context frames to see the camera's motion; the dynamics "
                             "stage reads none (set staged.dynamics_share=0 or model.camera=still)")
        if frames is None:
            return Start(observe_velocity(state, earlier, self.cfg.velocity_gate, paired=order is not None),
                         order=order)
        return self.begin(state, earlier, frames[:, t - 1], frames[:, t], order)


class Detected(EntitySource):
    """The segmenter's detections: the top N by score are the entities, the future frames' detections,
    associated with them (model.association, model.targets), the targets."""

    def entities_of(self, dets: Sequence[Detections]) -> Entities:
        """:func:`select_entities` with this model's N, size, patch and ``min_score``."""
        m = self.model
        return select_entities(dets, self.cfg.entities, m.image_size, self.cfg.dynamics.patch_size,
                               self.cfg.min_score, m.drawn_size)

    def with_movers(self, dets: Sequence[Detections], before: torch.Tensor, images: torch.Tensor
                    ) -> list[Detections]:
        """``dets`` of ``images`` with what moved since ``before`` (:class:`Movers`; here as they are)."""
        return list(dets)

    def encode(self, image: torch.Tensor, labels: list[dict[str, torch.Tensor]] | None = None,
               before: torch.Tensor | None = None) -> tuple[Entities, dict[str, torch.Tensor]]:
        """Entities of the input frame I^t, and L_seg on its pseudo ``labels`` when given; with the frame
        ``before`` it, :meth:`with_movers` first."""
        seg = self.model.segmenter
        seg_losses: dict[str, torch.Tensor] = {}
        if labels is not None and not self.cfg.freeze_segmenter:
            dets, seg_losses = seg.detect_and_losses(image, labels)
        else:  # a frozen segmenter is in eval mode whatever the model's (OPA.train)
            with torch.set_grad_enabled(torch.is_grad_enabled() and not self.cfg.freeze_segmenter):
                dets = seg.detect(image)
        if before is not None:
            dets = self.with_movers(dets, before, image)
        return self.entities_of(dets), seg_losses

    def observed(self, state: Entities, before: torch.Tensor, image: torch.Tensor) -> Start:
        """``state`` with the motion seen since the frame ``before``: the association with its detections,
        found as the future frames' targets are (no gradient, BatchNorm's statistics left alone)."""
        return self.begin(state, self.entities_of(self.model.segmenter.detect_targets(before)), before, image)

    def observe(self, image, history, gt):
        before = history[:, -1] if history is not None and history.shape[1] else None
        state, _ = self.encode(image, before=before)
        return Start(state) if before is None else self.observed(state, before, image)

    def observe_training(self, frames, context, labels, gt):
        c0 = context - 1
        before = frames[:, c0 - 1] if c0 else None
        state, seg = self.encode(frames[:, c0], labels, before=before)
        return (Start(state) if before is None else self.observed(state, before, frames[:, c0])), seg

    def targets(self, frames, context, start, cams, gt):
        b, k_steps = frames.shape[0], frames.shape[1] - context
        # The real future frames' detections only pick targets: one batched pass, no gradient; with
        # model.movers each with what moved since the frame before (as a stage-1 cache holds them).
        future = self.model.segmenter.detect_targets(frames[:, context:].flatten(0, 1)) if k_steps else []
        if k_steps:
            future = self.with_movers(future, frames[:, context - 1:-1].flatten(0, 1),
                                      frames[:, context:].flatten(0, 1))

        def found_at(k: int, pred: Entities) -> dict[str, torch.Tensor]:
            return associated([future[i * k_steps + (k - 1)] for i in range(b)], pred, self.cfg)
        return tracked(in_camera(found_at, cams, self.model.image_size), start.state, self.cfg.targets)

    def observe_cached(self, objects, context, frames):
        t = context - 1
        state = self.entities_of([movers_lib.without_movers(d) for d in objects.detections(t)])
        earlier = self.entities_of(objects.detections(t - 1)) if t else None
        return self._cached_start(state, earlier, frames, t)

    def cached_targets(self, objects, start, cams):
        def found_at(k: int, pred: Entities) -> dict[str, torch.Tensor]:
            return associated(objects.detections(k), pred, self.cfg)
        return tracked(in_camera(found_at, cams, self.model.image_size), start.state, self.cfg.targets)


class Movers(Detected):
    """model.movers: the detections joined by the objects the flow saw move since the context frame before
    (opa.model.movers), each entity starting with the motion the flow measured, not an association's."""

    def with_movers(self, dets, before, images):
        return movers_lib.with_movers(self.model.segmenter, dets, before, images, self.cfg.entities,
                                      self.cfg.min_score)

    def observed(self, state, before, image):
        return Start(measured(state))  # the flow gave every entity its motion: the frame before needs no pass

    def observe_cached(self, objects, context, frames):
        # What a cache found by motion in the input frame is an entity only where a rollout sees the frame
        # before it too (context > 1), and then the motion it measured is every entity's.
        t = context - 1
        if t:
            return Start(measured(self.entities_of(objects.detections(t))))
        return super().observe_cached(objects, context, frames)


class GroundTruth(EntitySource):
    """The oracle (``opa-oracle``): the input frame's largest N visible ground-truth objects, and as targets the
    same objects' ground truth on each later frame."""

    def encode(self, image: torch.Tensor, gt: dict[str, torch.Tensor], t: int = 0, order: torch.Tensor | None = None
               ) -> tuple[Entities, torch.Tensor]:
        """Entities from the ground truth of clip frame ``t``: x from the boxes, m from the masks, f by the
        segmenter's RoIAlign at the boxes. Returns them and the chosen objects' indices."""
        m = self.model
        n, p = self.cfg.entities, self.cfg.dynamics.patch_size
        boxes, masks, vis, order = gt_slots(gt, t, n, m.image_size, order)
        b, n = order.shape  # a given order may name any number of objects
        xyxy = cxcywh_to_xyxy(boxes, m.image_size)
        feats, _ = m.segmenter.patches(image, list(xyxy))
        feats = feats.view(b, n, *feats.shape[1:]).float()  # float32 under bf16 autocast too, as select_entities
        masks_p = crop(masks.flatten(0, 1)[:, None], boxes.flatten(0, 1)[:, None], p).view(b, n, p, p)
        shapes = None
        if m.drawn_size:
            r = m.drawn_size
            shapes = crop(masks.flatten(0, 1)[:, None], boxes.flatten(0, 1)[:, None], r).view(b, n, r, r)
            shapes = shapes * vis[..., None, None]
        ent = Entities(boxes, feats * vis[..., None, None, None], masks_p * vis[..., None, None], vis, vis.float(),
                       shapes=shapes)
        return ent, order

    def _from_gt(self, image: torch.Tensor, before: torch.Tensor | None, gt: dict[str, Any], c0: int, what: str
                 ) -> Start:
        if gt is None or "masks" not in gt:
            raise ValueError(what)
        state, order = self.encode(image, gt, c0)
        if before is None:
            return Start(state, order=order)
        with torch.no_grad():
            return self.begin(state, self.encode(before, gt, c0 - 1, order)[0], before, image, order)

    def observe(self, image, history, gt):
        c0 = 0 if history is None else history.shape[1]
        return self._from_gt(image, history[:, -1] if c0 else None, gt, c0,
                             "opa-oracle needs the input frame's ground-truth boxes and masks")

    def observe_training(self, frames, context, labels, gt):
        c0 = context - 1
        start = self._from_gt(frames[:, c0], frames[:, c0 - 1] if c0 else None, gt, c0,
                              "opa-oracle trains on ground-truth boxes and masks; the clips have none")
        return start, self.model.segmenter.losses(frames[:, c0], labels) if labels is not None else {}

    def targets(self, frames, context, start, cams, gt):
        c0 = context - 1

        def objects_at(k: int) -> Entities:
            with torch.no_grad():
                return self.encode(frames[:, c0 + k], gt, c0 + k, start.order)[0]
        return in_camera(same_objects(objects_at), cams, self.model.image_size)

    def _slots(self, objects: FrameObjects, t: int, order: torch.Tensor) -> Entities:
        m = self.model
        return cached_slots(objects, t, order, m.image_size, self.cfg.dynamics.patch_size, m.drawn_size)

    def observe_cached(self, objects, context, frames):
        t = context - 1
        valid = torch.arange(objects.boxes.shape[2], device=objects.boxes.device)[None] < objects.count[:, :1]
        order = largest_visible({"boxes": objects.boxes, "visible": objects.scores > 0, "valid": valid},
                                t, self.cfg.entities)
        state = self._slots(objects, t, order)
        earlier = self._slots(objects, t - 1, order) if t else None
        return self._cached_start(state, earlier, frames, t, order)

    def cached_targets(self, objects, start, cams):
        return in_camera(same_objects(lambda k: self._slots(objects, k, start.order)), cams, self.model.image_size)
