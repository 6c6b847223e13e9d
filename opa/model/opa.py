"""The OPA model: segmenter -> dynamics -> generator, rolled out from one frame.

Each predicted step is D on the entities (Eq. 1), then G on the frame (Eq. 3). Where the entities
come from -- the segmenter's detections, the oracle's ground truth, the objects that move -- is an
:class:`opa.model.sources.EntitySource`; L_con's targets are found by :mod:`opa.model.targets`; the
objective (Eqs. 2, 10, 11) is :mod:`opa.model.losses`.

x_seg, p_seg = (f_seg, m_seg) on the future frame come from running the
segmenter on the real frame and associating its detections with the
predicted entities by box-centroid proximity (targets detached); u are those
detections' binary masks in the image. L_seg is the Mask R-CNN loss on the
pseudo labels, so the segmenter keeps learning during joint training.
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

import torch
from torch import nn

from opa.motion import camera
from opa.model import losses as losses_lib
from opa.model.boxes import cxcywh_to_xyxy
from opa.model.config import ModelConfig
from opa.model.dynamics import Dynamics
from opa.model.entities import Entities, FrameObjects, patch_mask, select_entities
from opa.model.generator import Generator
from opa.model.losses import LossConfig
from opa.model.sources import Detected, EntitySource, GroundTruth, Movers
from opa.segmenter.model import Segmenter, build_segmenter

# Re-exported: callers that build or feed a model import these from here.
__all__ = ["OPA", "ModelConfig", "LossConfig", "Entities", "FrameObjects", "patch_mask", "select_entities",
           "MAX_STEPS"]

# The longest rollout model.fallback keeps a decision for (steps past it never fall back).
MAX_STEPS = 64


class OPA(nn.Module):
    """Object-centric video prediction: predicts K frames and the objects in them from one frame.

    With ``oracle`` (the ``opa-oracle`` baseline) the entities are the ground-truth objects
    (:class:`opa.model.sources.GroundTruth`) in place of the segmenter's detections.
    """

    def __init__(self, cfg: ModelConfig, oracle: bool = False, load_init: bool = True):
        super().__init__()
        self.cfg = cfg
        self.oracle = oracle
        # load_init=False: a checkpoint will restore every weight, so the init files need not exist.
        self.segmenter: Segmenter = build_segmenter(cfg.segmenter, load_weights=load_init)
        self.dynamics = Dynamics(cfg.dynamics)
        self.generator = Generator(cfg.generator)
        if cfg.freeze_segmenter:
            self.segmenter.requires_grad_(False)
        # Step k+1 copies the input frame where copy_steps[k] (model.fallback, set by validation).
        self.register_buffer("copy_steps", torch.zeros(MAX_STEPS, dtype=torch.bool))

    def train(self, mode: bool = True) -> "OPA":
        """As nn.Module's; a frozen segmenter (model.freeze_segmenter) stays in eval mode, so no pass of it
        -- the input frame's detections, the oracle's RoIAlign patches -- moves its BatchNorm statistics:
        fixed means those too, or a "frozen" segmenter would still change under training."""
        super().train(mode)
        if self.cfg.freeze_segmenter:
            self.segmenter.eval()
        return self

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # Checkpoints from before model.fallback hold no copy_steps: none of their steps falls back.
        state_dict.setdefault(prefix + "copy_steps", torch.zeros_like(self.copy_steps))
        # Checkpoints from when the model could scale its motion hold its scales: no kept option reads them.
        state_dict.pop(prefix + "motion_scale", None)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def set_fallback(self, model_mse: torch.Tensor, copy_mse: torch.Tensor) -> list[int]:
        """model.fallback from validation's MSE per clip and step, ``model_mse`` and ``copy_mse`` (N, K): step k
        keeps the model's frame only where its mean over the N clips is below copy-last's, else it copies the
        input frame from now on; returns those steps. One clip (or a (K,) tensor) is no evidence that a win carries
        over to the next clip (on a recording cut in time the next minute looks otherwise), so every step copies."""
        model_mse = model_mse.reshape(-1, model_mse.shape[-1])
        copy_mse = copy_mse.reshape(-1, copy_mse.shape[-1])
        if model_mse.shape[0] < 2:
            worse = torch.ones(model_mse.shape[1], dtype=torch.bool)
        else:
            worse = (model_mse.double().mean(0) >= copy_mse.double().mean(0)).cpu()
        self.copy_steps.zero_()
        self.copy_steps[: len(worse)] = worse[:MAX_STEPS]
        return self.fallback_steps()

    def fallback_steps(self) -> list[int]:
        """The predicted steps (1-based) that copy the input frame (model.fallback); [] when off."""
        return [k + 1 for k in torch.nonzero(self.copy_steps).flatten().tolist()] if self.cfg.fallback else []

    @property
    def source(self) -> EntitySource:
        """Where the entities and L_con's targets come from: the ground truth (the oracle), or the segmenter's
        detections, with model.movers joined by what the flow saw move."""
        if self.oracle:
            return GroundTruth(self)
        return Movers(self) if self.cfg.movers else Detected(self)

    @property
    def carried(self) -> bool:
        """D keeps the input features (dynamics.features: carry): L_con's patch term compares masks."""
        return self.cfg.dynamics.features == "carry"

    @property
    def image_size(self) -> int:
        return self.cfg.segmenter.image_size

    @property
    def mask_resolution(self) -> int:
        """The resolution a cache keeps the objects' masks at: D's patch, or G's mask_size where finer."""
        return max(self.cfg.dynamics.patch_size, self.cfg.generator.mask_size)

    @property
    def drawn_size(self) -> int:
        """select_entities' ``shape``: G's mask_size where it differs from D's patch, else 0 (none kept)."""
        m = self.cfg.generator.mask_size
        return 0 if m == self.cfg.dynamics.patch_size else m

    def encode_gt(self, image: torch.Tensor, gt: dict[str, torch.Tensor], t: int = 0,
                  order: torch.Tensor | None = None) -> tuple[Entities, torch.Tensor]:
        """The oracle's entities of clip frame ``t`` and the chosen objects (:meth:`GroundTruth.encode`)."""
        return GroundTruth(self).encode(image, gt, t, order)

    def step(self, image: torch.Tensor, state: Entities, found: Entities | None = None,
             cam: torch.Tensor | None = None, hold: float = 0.0, drawn: dict[str, Any] | None = None
             ) -> tuple[Entities, dict[str, Any]]:
        """One predicted step: D on the entities (Eq. 1), then G (Eq. 3) from the image I^t.

        ``found`` are the entities as they lie in ``image`` (where G takes background and
        object pixels from); by default ``state`` itself, the paper's I^t and x_seg^t.
        ``cam`` (B, 3, 3; model.camera): the camera's motion since ``image``, which moves the image, the
        found boxes and D's boxes (D's own state stays in ``image``'s coordinates). ``hold`` (pixels;
        model.hold_below): an entity whose drawn box moved less than that from ``found``'s is drawn exactly
        at it, its pixels ``image``'s own. ``drawn``: the output of an earlier step from the same ``image`` and
        ``found``, whose input masks and inpainting G takes rather than computes again (not with ``cam``,
        which moves them).
        """
        found = state if found is None else found
        nxt = self.advance(state)
        boxes, feats, masks = nxt.boxes, nxt.feats, nxt.masks
        src_boxes = found.boxes
        held = None
        if hold > 0:
            shift = torch.linalg.vector_norm(boxes[..., :2] - found.boxes[..., :2], dim=-1) * self.image_size
            held = state.valid & (shift < hold)
            boxes = torch.where(held[..., None], found.boxes, boxes)
        if cam is not None:
            image = camera.warp_image(image, cam)
            src_boxes = camera.warp_boxes(src_boxes, cam, self.image_size)
            boxes = camera.warp_boxes(boxes, cam, self.image_size)
        if not self.cfg.loss.pred_trains_dynamics:
            boxes, feats, masks = boxes.detach(), feats.detach(), masks.detach()
        out = self.generator(image, src_boxes, found.drawn, boxes, feats, masks, state.valid, held=held,
                             source=drawn if cam is None else None)
        out.update({"boxes_in": state.boxes, "boxes": boxes, "boxes_xyxy": cxcywh_to_xyxy(boxes, self.image_size),
                    "masks": masks, "feats": feats, "valid": state.valid, "scores": state.scores, "held": held})
        return nxt, out

    def advance(self, state: Entities) -> Entities:
        """D's step alone (Eq. 1): the entities at t+1, their velocity the centres' motion of this step."""
        boxes, feats, masks = self.dynamics(state.boxes, state.feats, state.masks, state.valid, state.velocity)
        return Entities(boxes, feats, masks, state.valid, state.scores, velocity=boxes[..., :2] - state.boxes[..., :2])

    # Evaluation hands rollout() the frames before the input frame (clips.context > 1).
    takes_history = True

    def rollout(self, image: torch.Tensor, steps: int, gt: dict[str, torch.Tensor] | None = None,
                history: torch.Tensor | None = None, fallback: bool = True) -> list[dict[str, Any]]:
        """From one frame (B, 3, S, S), ``steps`` predicted frames; each predicted frame feeds the next step.

        With model.fallback (and ``fallback``; validation, which decides it, turns it off) the steps
        of :meth:`fallback_steps` return the input frame as ``I_hat``, ``out["fallback"]`` True.

        ``history`` (B, C-1, 3, S, S): the context frames before ``image``, oldest first; the
        entities then start with the centre motion observed from the last of them. ``gt`` (the
        clip's ground truth, its frame C-1 the input) only for the oracle.
        """
        start = self.source.observe(image, history, gt)
        outs = self.unroll(image, start.state, steps, cams=self._cams(start.hom, steps), hold=self.cfg.hold_below)
        return self.guard(image, outs) if fallback else outs

    def guard(self, image: torch.Tensor, outs: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """The rollout ``outs`` from ``image`` (``rollout(..., fallback=False)``) as model.fallback gives it: at
        :meth:`fallback_steps` ``I_hat`` is ``image`` and ``fallback`` True, all else (D's boxes, masks) as it was.

        New dicts, ``outs`` left as they are: evaluation scores both from one rollout."""
        copied = set(self.fallback_steps())
        return [{**out, "I_hat": image.clone(), "fallback": True} if k in copied else out
                for k, out in enumerate(outs, 1)]

    @staticmethod
    def _cams(hom: torch.Tensor | None, steps: int) -> list[torch.Tensor] | None:
        return None if hom is None else camera.extrapolate(hom, steps)

    def unroll(self, image: torch.Tensor, state: Entities, steps: int,
               on_step: Callable[[int, Entities, dict[str, Any]], None] | None = None,
               cams: Sequence[torch.Tensor] | None = None, hold: float = 0.0) -> list[dict[str, Any]]:
        """``steps`` predicted frames from the entities ``state`` of the real frame ``image``.

        ``copy_from`` says what G copies from at each step: the previous prediction and the
        entities there (the paper), or the real frame and the entities as found in it.
        ``on_step(k, state, out)`` sees every step (the losses use it). ``cams[k-1]`` is the camera's
        motion H^k from ``image`` to step k (model.camera); at step k an entity whose drawn box moved less
        than k x ``hold`` px is drawn where it was (model.hold_below).
        """
        real, first = image, state
        outs = []
        for k in range(1, steps + 1):
            if self.cfg.copy_from == "input":
                # Every step draws from the same frame and entities: G's input masks and inpainting are
                # computed at the first (and where the camera moves, at every step: see step).
                state, out = self.step(real, state, found=first, cam=None if cams is None else cams[k - 1],
                                       hold=hold * k, drawn=outs[0] if outs else None)
            else:
                state, out = self.step(image, state)
            if on_step is not None:
                on_step(k, state, out)
            image = out["I_hat"]
            outs.append(out)
        return outs

    def losses(self, frames: torch.Tensor, targets: list[list[dict[str, torch.Tensor]]] | None = None,
               gt: dict[str, torch.Tensor] | None = None, context: int = 1
               ) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
        """L (Eq. 11) on a batch of clips (B, C + K, 3, S, S); ``targets[t]`` are frame t's pseudo labels.

        The paper's joint step: the segmenter finds the entities of the input frame (and
        learns from L_seg), and its detections on the real future frames, associated with
        the predicted entities, are the targets. ``gt`` (the clips' ground truth) is read by
        the oracle only. With ``context`` C > 1 the input is clip frame C-1, and the entities
        start with the motion observed from frame C-2. Returns the loss terms (``L``,
        ``L_pred``, ``L_con``, ``L_seg`` and parts) and the rollout.
        """
        lc = self.cfg.loss
        c0 = context - 1
        use_seg = targets is not None and lc.c2 > 0 and not self.cfg.freeze_segmenter
        source = self.source
        start, seg = source.observe_training(frames, context, targets[c0] if use_seg else None, gt)
        cams = self._cams(start.hom, frames.shape[1] - context)
        targets_at = source.targets(frames, context, start, cams, gt)
        terms, outs = losses_lib.prediction_losses(self.unroll, frames[:, c0:], start.state, targets_at, lc,
                                                   self.carried, cams)
        return losses_lib.with_segmentation(terms, seg, lc), outs

    def cached_losses(self, frames: torch.Tensor, objects: FrameObjects, context: int = 1
                      ) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
        """L_pred + c1 L_con (Eqs. 10, 2) from objects found once (stage 1 of the staged schedule).

        The same rollout and targets as :meth:`losses`, with the segmenter's outputs read from
        the cache instead of computed. No Mask R-CNN pass, so only D and G learn.
        """
        source = self.source
        start = source.observe_cached(objects, context, frames)
        cams = self._cams(start.hom, frames.shape[1] - context)
        targets_at = source.cached_targets(objects.since(context - 1), start, cams)
        return losses_lib.prediction_losses(self.unroll, frames[:, context - 1:], start.state, targets_at,
                                            self.cfg.loss, self.carried, cams)

    def dynamics_losses(self, objects: FrameObjects, context: int = 1, frames: torch.Tensor | None = None
                        ) -> dict[str, torch.Tensor]:
        """c1 L_con (Eq. 2) alone, over D's rollout along the cached clip: the dynamics stage.

        D rolls the entities of the cached input frame forward through every later clip frame, each
        step's prediction feeding the next, against that frame's targets; G renders nothing, so a step
        costs D alone. With model.camera the clip's ``frames`` give the camera's motion (the dynamics
        stage's batches, which hold none, cannot: it refuses).
        """
        source = self.source
        start = source.observe_cached(objects, context, frames)
        steps = objects.boxes.shape[1] - context
        targets_at = source.cached_targets(objects.since(context - 1), start, self._cams(start.hom, steps))
        return losses_lib.dynamics_losses(self.advance, start.state, targets_at, steps, self.cfg.loss, self.carried)

    def cached_rollout(self, image: torch.Tensor, objects: FrameObjects, steps: int, context: int = 1,
                       history: torch.Tensor | None = None) -> list[dict[str, Any]]:
        """:meth:`rollout` with the input frame's (clip frame ``context`` - 1) objects read from a stage-1 cache;
        ``history`` (the context frames before it) only for model.camera."""
        frames = None if history is None else torch.cat([history, image[:, None]], 1)
        start = self.source.observe_cached(objects, context, frames)
        return self.unroll(image, start.state, steps, cams=self._cams(start.hom, steps), hold=self.cfg.hold_below)
