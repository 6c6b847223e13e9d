"""The OPA model: segmenter -> dynamics -> generator, rolled out from one frame.

Training objective (paper, Eqs. 2, 10, 11):

    L_con  = ||m_dyn * f_dyn - m_seg * f_seg||^2 + ||x_dyn - x_seg||^2          (2)
    L_pred = ||I_hat - I||^2 + ||I_un - I||^2 + alpha ||u * I_hat - u * I||^2    (10)
    L      = L_pred + c1 L_con + c2 L_seg                                      (11)

x_seg, p_seg = (f_seg, m_seg) on the future frame come from running the
segmenter on the real frame and associating its detections with the
predicted entities by box-centroid proximity (targets detached); u are those
detections' binary masks in the image. L_seg is the Mask R-CNN loss on the
pseudo labels, so the segmenter keeps learning during joint training.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Callable, Literal, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from opa.motion import camera
from opa.model.association import associate
from opa.config import option
from opa.data.clips import largest_visible
from opa.model.boxes import box_cover, crop, cxcywh_to_xyxy, paste, xyxy_to_cxcywh
from opa.model.dynamics import Dynamics, DynamicsConfig
from opa.model.generator import Generator, GeneratorConfig
from opa.model import movers as movers_lib
from opa.segmenter.model import Detections, Segmenter, SegmenterConfig, build_segmenter


# The longest rollout model.fallback keeps a decision for (steps past it never fall back).
MAX_STEPS = 64


@dataclass
class LossConfig:
    c1: float = option(1.0, "weight of L_con (Eq. 11)")
    c2: float = option(1.0, "weight of L_seg (Eq. 11)")
    alpha: float = option(1.0, "weight of the foreground term of L_pred (Eq. 10)")
    con_box: float = option(1.0, "weight of the box term of L_con (boxes are normalised to [0, 1])")
    box_loss: Literal["l2", "l1"] = option(
        "l2", "the box term of L_con: l2 = ||x_dyn - x_seg||^2 (Eq. 2), whose best guess where an object may or "
        "may not move is the mean motion, a box moved part way that G paints where the object is in no future; "
        "l1 = |x_dyn - x_seg|, whose best guess is the median: a block that falls in fewer than half of the cases "
        "like it is held, one that falls in more is moved the whole way, and wrongly associated targets pull less")
    con_patch: float = option(1e-2, "weight of the masked-feature term of L_con (RoIAlign features are large)")
    ssim: float = option(
        0.0, "weight of a structural term w (1 - SSIM(I_hat, I)) added to L_pred (beyond the paper; SSIM as "
        "evaluation scores it: Gaussian window 11, sigma 1.5). Squared error alone is least where G blurs an "
        "object whose place is unsure, so it learns to paint a smear; SSIM compares local structure and "
        "contrast, so a smear costs it what a sharp object in the wrong place costs (Zhao et al. 2017). Off: at "
        "0.02, 0.1 and 0.5 on one quickstart's data, OPA's SSIM moved by -0.0007 to +0.0004 on either look, 0.5 lost "
        "MSE, and each stage-1 step took a quarter longer (docs/results.md, twenty-first session)")
    pred_trains_dynamics: bool = option(
        True, "L_pred's gradient reaches D through G (the paper: everything trains jointly); false: D learns where "
        "objects go and what they look like from L_con alone, and L_pred trains G. Measured on the oracle "
        "(docs/results.md): with it on, the rendering stages undid part of what the dynamics stage taught D")
    seg_frames: Literal["first", "all"] = option(
        "first", "frames whose pseudo labels give L_seg: the input frame only, or every clip frame")


@dataclass
class ModelConfig:
    segmenter: SegmenterConfig = field(default_factory=SegmenterConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    entities: int = option(6, "N: entities tracked per sequence (top detections of the input frame by score)")
    min_score: float = option(
        0.0, "detections scoring below this are not entities (0: the top N whatever their score); where the "
        "segmenter is unsure, as on a look it never saw, the frame is then copied rather than painted over")
    min_score_keep: float = option(
        0.0, "when above 0, training lowers min_score (in steps of 0.05, to 0.5 at the least) to the highest score at "
        "which the segmenter still finds this share of the val split's motion masks (pseudo labels) that it finds "
        "at 0.5 (opa.training.calibrate); the run's config.yaml and checkpoints hold the score chosen; 0: as set")
    target_min_score: float = option(
        0.0, "future detections scoring below this are no L_con targets (0: every detection, the authors'): a weak "
        "segmenter's unsure detections teach D motion that is association noise")
    association: Literal["nearest", "hungarian"] = option(
        "nearest", "nearest: each entity takes the nearest detection (the authors'); hungarian: one-to-one")
    targets: Literal["predicted", "tracked", "extrapolated"] = option(
        "predicted", "what a future frame's detections are associated with to give L_con's targets: predicted = "
        "D's predicted box (the authors'), so a D that moves a box next to another object is taught that object's "
        "motion; tracked = the entity's target at the step before (its box in the input frame at the first), so "
        "the targets follow the objects whatever D predicts; extrapolated = tracked, moved on by the target's "
        "motion over the step before that (constant velocity, from the second step): a falling block is looked for "
        "where it is heading, not beside the block it fell from")
    gate: float | None = option(0.25, "hungarian: leave pairs farther apart than this (image fraction) unmatched")
    freeze_segmenter: bool = option(
        False, "keep the segmenter fixed in joint training, its weights and BatchNorm statistics (off: it trains, "
        "as the paper)")
    velocity_gate: float = option(
        0.1, "with clips.context > 1: an entity's partner in the context frame before lies at most this far away "
        "(image fraction); farther, or none, and it starts at rest")
    fallback: bool = option(
        False, "do no harm: at each predicted step where the last validation's MSE was above copy-last's, the "
        "predicted frame is the input frame (boxes and masks stay D's); which steps is saved with the model, said "
        "at every validation and in every evaluation")
    fit_motion: bool = option(
        False, "at each validation, each predicted step's box motion (from the input frame's box) is scaled by "
        "the value of motion_grid whose validation MSE is least, a shrinkage that D's first step in particular "
        "needs: from one frame it cannot tell a block at rest from one already falling. D's own rollout is "
        "unchanged; the scaled boxes are what G draws and what the model reports. Saved with the model, said at "
        "every validation and in every evaluation. Needs copy_from: input")
    motion_grid: tuple[float, ...] = option(
        (0.0, 0.25, 0.5, 0.75, 1.0), "fit_motion: the scales tried (0: every box held where it was found)")
    camera: Literal["still", "affine", "homography"] = option(
        "still", "the camera's own motion (opa.motion.camera), with clips.context >= 2: the background's global motion "
        "between the last two context frames, fitted by RANSAC (OpenCV) to the DIS flow of the pixels no entity's "
        "box covers, is extrapolated over the horizon (H^k at step k); the frame G copies from and the entities' "
        "boxes in it move by H^k, D works in the input frame's coordinates (its observed velocity and L_con's "
        "targets with the camera's motion taken out) and its boxes are moved by H^k into the image. still: none "
        "(the paper); affine: rotation, scale, shift; homography: a full 3 x 3. Needs copy_from: input")
    movers: bool = option(
        False, "with clips.context >= 2: the objects that moved between the last two context frames, found by "
        "the pseudo labels' flow rule (opa.model.movers), join the segmenter's detections where they overlap none of its "
        "entities, with the motion the flow measured; the future frames' L_con targets include those moving since "
        "the frame before. What the segmenter misses of what already moves is then still predicted")
    hold_below: float = option(
        0.0, "pixels per step: an entity whose predicted centre at step k lies less than k x this (at the model's "
        "resolution) from its box in the input frame is drawn exactly there; with generator.appearance warp and "
        "refine_background false its pixels are that frame's own (no resampling, correction or refinement; with "
        "model.camera, the camera-moved frame's), but where an object that moves uncovers it: a "
        "motion that small is more often D's noise on a block at rest than a block's fall, and a sub-pixel shift "
        "blurs the block in both cases. Only where the model predicts "
        "(validation, so best.ckpt and model.fallback / fit_motion judge the held drawing; evaluation; opa predict): "
        "training's steps draw D's own boxes, so L_pred's gradient reaches every box D moves, however little. "
        "D's own state is unchanged. 0: off. Needs copy_from: input")
    copy_from: Literal["previous", "input"] = option(
        "previous", "the frame G copies background and object pixels from at each step: previous = the previous "
        "predicted frame (Eq. 7 read literally, the paper); input = the last real frame, with the objects' boxes "
        "and masks in it, so blur does not compound over the rollout")

    def __post_init__(self) -> None:
        if self.fit_motion and self.copy_from != "input":
            raise ValueError("fit_motion scales each step's motion from the input frame's boxes, so it needs "
                             "copy_from: input (set model.copy_from=input or model.fit_motion=false)")
        if self.hold_below < 0:
            raise ValueError(f"hold_below is a distance in pixels, at least 0; got {self.hold_below}")
        if self.hold_below > 0 and self.copy_from != "input":
            raise ValueError("hold_below measures each entity's motion from its box in the input frame, so it needs "
                             "copy_from: input (set model.copy_from=input or model.hold_below=0)")
        if self.camera not in ("still", "affine", "homography"):
            raise ValueError(f"camera must be still, affine or homography, got {self.camera!r}")
        if self.camera != "still" and self.copy_from != "input":
            raise ValueError("camera moves the input frame by the camera's motion at each step, so it needs "
                             "copy_from: input (set model.copy_from=input or model.camera=still)")
        if self.movers and self.camera != "still":
            raise ValueError("movers measure each object's motion in the image, the camera's motion with it, and "
                             "model.camera takes the camera's out of the entities' motion: set model.movers=false or "
                             "model.camera=still")
        if self.fit_motion and not self.motion_grid:
            raise ValueError("fit_motion needs at least one scale in motion_grid")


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
    step: int = 0  # predicted steps since the observed frame (D's step_input reads the next one's number)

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


def _gt_at(gt: dict[str, torch.Tensor], t: int, n: int, image_size: int, order: torch.Tensor | None = None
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
    cxcywh, sel_vis = _slot_boxes(boxes, vis, order, image_size)
    return cxcywh, _take(masks, order), sel_vis, order


def _take(values: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    """Rows ``order`` (B, N; -1 reads row 0) of per-object ``values`` (B, O, ...): (B, N, ...)."""
    return values[torch.arange(values.shape[0], device=values.device)[:, None], order.clamp(min=0)]


def _slot_boxes(boxes: torch.Tensor, visible: torch.Tensor, order: torch.Tensor, image_size: int
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Objects ``order`` of (B, O, 4) xyxy ``boxes`` as normalised cxcywh entity boxes, and which are visible;
    an empty or hidden slot gets a small placeholder box (never drawn: it is not valid)."""
    vis = _take(visible, order) & (order >= 0)
    cxcywh = xyxy_to_cxcywh(_take(boxes, order), image_size)
    return torch.where(vis[..., None], cxcywh, cxcywh.new_tensor([0.5, 0.5, 0.1, 0.1])), vis


class OPA(nn.Module):
    """Object-centric video prediction: predicts K frames and the objects in them from one frame.

    With ``oracle`` (the ``opa-oracle`` baseline) the entities are the ground-truth
    objects of the input frame (boxes and masks; features by RoIAlign at those boxes)
    and the future targets of L_con are the same objects' ground truth, in place of the
    segmenter's detections and the centroid association: the upper bound that needs
    annotations, as CVP is in the paper.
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
        # Step k+1 scales its boxes' motion by motion_scale[k] (model.fit_motion, set by validation).
        self.register_buffer("motion_scale", torch.ones(MAX_STEPS))

    def train(self, mode: bool = True) -> "OPA":
        """As nn.Module's; a frozen segmenter (model.freeze_segmenter) stays in eval mode, so no pass of it
        -- the input frame's detections, the oracle's RoIAlign patches -- moves its BatchNorm statistics:
        fixed means those too, or a "frozen" segmenter would still change under training."""
        super().train(mode)
        if self.cfg.freeze_segmenter:
            self.segmenter.eval()
        return self

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # Checkpoints from before model.fallback hold no copy_steps: none of their steps falls back;
        # from before model.fit_motion no motion_scale: every step moves as D says.
        state_dict.setdefault(prefix + "copy_steps", torch.zeros_like(self.copy_steps))
        state_dict.setdefault(prefix + "motion_scale", torch.ones_like(self.motion_scale))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def set_fallback(self, model_mse: torch.Tensor, copy_mse: torch.Tensor) -> list[int]:
        """model.fallback: steps (1-based) whose validation MSE ``model_mse[k]`` is above copy-last's
        ``copy_mse[k]`` copy the input frame from now on; returns them."""
        worse = (model_mse > copy_mse).cpu()
        self.copy_steps.zero_()
        self.copy_steps[: len(worse)] = worse[:MAX_STEPS]
        return self.fallback_steps()

    def fallback_steps(self) -> list[int]:
        """The predicted steps (1-based) that copy the input frame (model.fallback); [] when off."""
        return [k + 1 for k in torch.nonzero(self.copy_steps).flatten().tolist()] if self.cfg.fallback else []

    def set_motion_scales(self, mse: torch.Tensor) -> list[float]:
        """model.fit_motion: ``mse`` (G, K) is the validation MSE of each step with every box's motion
        scaled by ``motion_grid[g]``; each step takes the scale of least MSE from now on. Returns them."""
        grid = torch.tensor(self.cfg.motion_grid, dtype=self.motion_scale.dtype)
        best = grid[mse.cpu().argmin(0)]
        self.motion_scale.fill_(1.0)
        self.motion_scale[: len(best)] = best[:MAX_STEPS]
        return self.motion_scales(len(best))

    def motion_scales(self, steps: int) -> list[float]:
        """The scales of the first ``steps`` steps' motion (model.fit_motion); [] when off."""
        return self.motion_scale[:steps].tolist() if self.cfg.fit_motion else []

    def _scales(self, steps: int, motion_scale: float | None) -> list[float] | None:
        """Per-step motion scales of a rollout: ``motion_scale`` at every step when given (validation tries
        each of motion_grid so), else the fitted ones with model.fit_motion, else None (D's motion)."""
        if motion_scale is not None:
            return [motion_scale] * steps
        return self.motion_scales(steps) or None

    @property
    def _carried(self) -> bool:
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
    def _shape(self) -> int:
        """select_entities' ``shape``: G's mask_size where it differs from D's patch, else 0 (none kept)."""
        m = self.cfg.generator.mask_size
        return 0 if m == self.cfg.dynamics.patch_size else m

    def encode(self, image: torch.Tensor, targets: list[dict[str, torch.Tensor]] | None = None,
               before: torch.Tensor | None = None) -> tuple[Entities, dict[str, torch.Tensor]]:
        """Entities of the input frame I^t, and L_seg on its pseudo labels when ``targets`` are given; with
        model.movers and the frame ``before`` it, what moved since joins them (:meth:`with_movers`)."""
        seg_losses: dict[str, torch.Tensor] = {}
        if targets is not None and not self.cfg.freeze_segmenter:
            dets, seg_losses = self.segmenter.detect_and_losses(image, targets)
        else:  # a frozen segmenter is in eval mode whatever the model's (OPA.train)
            with torch.set_grad_enabled(torch.is_grad_enabled() and not self.cfg.freeze_segmenter):
                dets = self.segmenter.detect(image)
        if before is not None:
            dets = self.with_movers(dets, before, image)
        return self._entities_of(dets), seg_losses

    def with_movers(self, dets: Sequence[Detections], before: torch.Tensor, images: torch.Tensor
                    ) -> list[Detections]:
        """``dets`` of ``images`` (B, 3, S, S) with the objects that moved since ``before`` (model.movers; as
        they are without it)."""
        if not self._movers:
            return list(dets)
        return movers_lib.with_movers(self.segmenter, dets, before, images, self.cfg.entities, self.cfg.min_score)

    @property
    def _movers(self) -> bool:
        return self.cfg.movers and not self.oracle

    @staticmethod
    def _measured(state: Entities) -> Entities:
        """model.movers: each entity starts with the motion the flow measured (``state.seen``), in place of
        :meth:`observe_velocity`'s association with the frame before (padding slots at rest)."""
        assert state.seen is not None, "model.movers: the entities carry no measured motion"
        return replace(state, velocity=torch.nan_to_num(state.seen, nan=0.0).detach().float())

    def _entities_of(self, dets: Sequence[Detections]) -> Entities:
        """:func:`select_entities` with this model's N, size, patch and ``min_score``."""
        return select_entities(dets, self.cfg.entities, self.image_size, self.cfg.dynamics.patch_size,
                               self.cfg.min_score, self._shape)

    def _earlier_entities(self, image: torch.Tensor) -> Entities:
        """Entities of the context frame before the input, as the future frames' targets are found: no
        gradient, and BatchNorm's statistics left alone."""
        return self._entities_of(self.segmenter.detect_targets(image))

    def encode_gt(self, image: torch.Tensor, gt: dict[str, torch.Tensor], t: int = 0,
                  order: torch.Tensor | None = None) -> tuple[Entities, torch.Tensor]:
        """Entities from the ground truth of clip frame ``t`` (oracle): x from the boxes, m from the masks,
        f by the segmenter's RoIAlign at the boxes. Returns them and the chosen objects' indices."""
        n, p = self.cfg.entities, self.cfg.dynamics.patch_size
        boxes, masks, vis, order = _gt_at(gt, t, n, self.image_size, order)
        b, n = order.shape  # a given order may name any number of objects
        xyxy = cxcywh_to_xyxy(boxes, self.image_size)
        feats, _ = self.segmenter.patches(image, list(xyxy))
        feats = feats.view(b, n, *feats.shape[1:]).float()  # float32 under bf16 autocast too, as select_entities
        m = crop(masks.flatten(0, 1)[:, None], boxes.flatten(0, 1)[:, None], p).view(b, n, p, p)
        shapes = None
        if self._shape:
            r = self._shape
            shapes = crop(masks.flatten(0, 1)[:, None], boxes.flatten(0, 1)[:, None], r).view(b, n, r, r)
            shapes = shapes * vis[..., None, None]
        ent = Entities(boxes, feats * vis[..., None, None, None], m * vis[..., None, None], vis, vis.float(),
                       shapes=shapes)
        return ent, order

    def step(self, image: torch.Tensor, state: Entities, source: Entities | None = None, scale: float = 1.0,
             cam: torch.Tensor | None = None, hold: float = 0.0, drawn: dict[str, Any] | None = None
             ) -> tuple[Entities, dict[str, Any]]:
        """One predicted step: D on the entities (Eq. 1), then G (Eq. 3) from the image I^t.

        ``source`` are the entities as they lie in ``image`` (where G takes background and
        object pixels from); by default ``state`` itself, the paper's I^t and x_seg^t.
        ``scale`` (model.fit_motion) scales the boxes' change from ``source``'s for what G draws
        and the step reports; the returned state is D's own. ``cam`` (B, 3, 3; model.camera): the
        camera's motion since ``image``, which moves the image, the source boxes and D's boxes
        (D's own state stays in ``image``'s coordinates). ``hold`` (pixels; model.hold_below): an entity whose
        drawn box moved less than that from ``source``'s is drawn exactly at it, its pixels ``image``'s own.
        ``drawn``: the output of an earlier step from the same ``image`` and ``source``, whose input masks and
        inpainting G takes rather than computes again (not with ``cam``, which moves them).
        """
        source = state if source is None else source
        nxt = self.advance(state)
        boxes, feats, masks = nxt.boxes, nxt.feats, nxt.masks
        src_boxes = source.boxes
        if scale != 1.0:
            boxes = source.boxes + scale * (boxes - source.boxes)
        held = None
        if hold > 0:
            shift = torch.linalg.vector_norm(boxes[..., :2] - source.boxes[..., :2], dim=-1) * self.image_size
            held = state.valid & (shift < hold)
            boxes = torch.where(held[..., None], source.boxes, boxes)
        if cam is not None:
            image = camera.warp_image(image, cam)
            src_boxes = camera.warp_boxes(src_boxes, cam, self.image_size)
            boxes = camera.warp_boxes(boxes, cam, self.image_size)
        if not self.cfg.loss.pred_trains_dynamics:
            boxes, feats, masks = boxes.detach(), feats.detach(), masks.detach()
        out = self.generator(image, src_boxes, source.drawn, boxes, feats, masks, state.valid, held=held,
                             source=drawn if cam is None else None)
        out.update({"boxes_in": state.boxes, "boxes": boxes, "boxes_xyxy": cxcywh_to_xyxy(boxes, self.image_size),
                    "masks": masks, "feats": feats, "valid": state.valid, "scores": state.scores, "held": held})
        return nxt, out

    def advance(self, state: Entities) -> Entities:
        """D's step alone (Eq. 1): the entities at t+1, their velocity the centres' motion of this step."""
        boxes, feats, masks = self.dynamics(state.boxes, state.feats, state.masks, state.valid, state.velocity,
                                            state.scores, step=state.step + 1)
        return Entities(boxes, feats, masks, state.valid, state.scores, velocity=boxes[..., :2] - state.boxes[..., :2],
                        step=state.step + 1)

    # Evaluation hands rollout() the frames before the input frame (clips.context > 1).
    takes_history = True

    def rollout(self, image: torch.Tensor, steps: int, gt: dict[str, torch.Tensor] | None = None,
                history: torch.Tensor | None = None, fallback: bool = True, motion_scale: float | None = None
                ) -> list[dict[str, Any]]:
        """From one frame (B, 3, S, S), ``steps`` predicted frames; each predicted frame feeds the next step.

        With model.fallback (and ``fallback``; validation, which decides it, turns it off) the steps
        of :meth:`fallback_steps` return the input frame as ``I_hat``, ``out["fallback"]`` True.
        With model.fit_motion each step's motion is scaled by its fitted scale, or by
        ``motion_scale`` at every step when given (validation fits the scales so).

        ``history`` (B, C-1, 3, S, S): the context frames before ``image``, oldest first; the
        entities then start with the centre motion observed from the last of them
        (:meth:`observe_velocity`). ``gt`` (the clip's ground truth, its frame C-1 the input)
        only for the oracle.
        """
        c0 = 0 if history is None else history.shape[1]
        if self.oracle:
            if gt is None or "masks" not in gt:
                raise ValueError("opa-oracle needs the input frame's ground-truth boxes and masks")
            state, order = self.encode_gt(image, gt, c0)
            earlier = self.encode_gt(history[:, -1], gt, c0 - 1, order)[0] if c0 else None
        else:
            (state, _), order = self.encode(image, before=history[:, -1] if c0 else None), None
            # With movers the flow gives every entity its motion: the frame before needs no segmenter pass.
            earlier = self._earlier_entities(history[:, -1]) if c0 and not self._movers else None
            if c0 and self._movers:
                state = self._measured(state)
        hom = None
        if earlier is not None:
            state, hom = self._start(state, earlier, history[:, -1], image, order)
        outs = self._roll(image, state, steps, scales=self._scales(steps, motion_scale), cams=self._cams(hom, steps),
                          hold=self.cfg.hold_below)
        copied = set(self.fallback_steps()) if fallback else set()
        for k, out in enumerate(outs, 1):
            if k in copied:
                out["I_hat"], out["fallback"] = image.clone(), True
        return outs

    def _start(self, state: Entities, earlier: Entities, before: torch.Tensor, image: torch.Tensor,
               order: torch.Tensor | None = None) -> tuple[Entities, torch.Tensor | None]:
        """The input frame's entities with their observed velocity (:meth:`observe_velocity`) from the
        context frame ``before`` (entities ``earlier``), and with model.camera the camera's motion H from
        ``before`` to ``image`` (None when still), taken out of that velocity first."""
        hom = None
        if self.cfg.camera != "still":
            hom = self.camera_motion(before, image, [state, earlier])
            earlier = replace(earlier, boxes=camera.warp_boxes(earlier.boxes, hom, self.image_size))
        return self.observe_velocity(state, earlier, order), hom

    def camera_motion(self, before: torch.Tensor, image: torch.Tensor, entities: Sequence[Entities]) -> torch.Tensor:
        """H (B, 3, 3, float32) from ``before`` to ``image`` (B, 3, S, S): the background's motion (model.camera)
        from the flow of the pixels outside every valid box of ``entities`` (2 px margin)."""
        s = self.image_size
        covered = torch.zeros(image.shape[0], s, s, dtype=torch.bool)
        for ent in entities:
            covered |= box_cover(ent.boxes.detach().cpu(), ent.valid.cpu(), s, margin=2)
        return camera.fit_frames(before, image, ~covered, self.cfg.camera).to(image.device)

    @staticmethod
    def _cams(hom: torch.Tensor | None, steps: int) -> list[torch.Tensor] | None:
        return None if hom is None else camera.extrapolate(hom, steps)

    def _in_camera(self, targets_at: Callable[[int, Entities], dict[str, torch.Tensor]],
                   cams: list[torch.Tensor] | None) -> Callable[[int, Entities], dict[str, torch.Tensor]]:
        """``targets_at`` (found in the images) for entities in the input frame's coordinates (model.camera):
        the entities moved by H^k to find frame k's targets, whose boxes are moved back by H^-k; their image
        boxes stay as ``image_boxes`` (L_pred's u is pasted there)."""
        if cams is None:
            return targets_at

        def moved(k: int, pred: Entities) -> dict[str, torch.Tensor]:
            h = cams[k - 1]
            tgt = dict(targets_at(k, replace(pred, boxes=camera.warp_boxes(pred.boxes, h, self.image_size))))
            tgt["image_boxes"] = tgt["boxes"]
            tgt["boxes"] = camera.warp_boxes(tgt["boxes"], torch.linalg.inv(h.float()), self.image_size)
            return tgt
        return moved

    def observe_velocity(self, state: Entities, earlier: Entities, order: torch.Tensor | None = None) -> Entities:
        """``state`` with each entity's centre motion since the context frame before: x^t - x^{t-1}.

        The oracle's entities (``order`` given) are the same objects in both frames; the
        segmenter's are associated one to one by centroid (Hungarian, no pair farther
        apart than ``velocity_gate``). An entity with no partner starts at rest. (With model.movers
        the flow's measured motion stands in for this: :meth:`_measured`.)
        """
        motion = state.boxes[..., :2] - earlier.boxes[..., :2]
        if order is not None:
            velocity = torch.where((state.valid & earlier.valid)[..., None], motion, torch.zeros_like(motion))
        else:
            velocity = torch.zeros_like(motion)
            for i in range(state.boxes.shape[0]):
                kept = torch.nonzero(earlier.valid[i]).flatten()
                idx = associate(state.boxes[i, :, :2], state.valid[i], earlier.boxes[i, kept, :2], "hungarian",
                                self.cfg.velocity_gate)
                ok = idx >= 0
                velocity[i, ok] = state.boxes[i, ok, :2] - earlier.boxes[i, kept[idx[ok]], :2]
        return replace(state, velocity=velocity.detach().float())

    def _roll(self, image: torch.Tensor, state: Entities, steps: int,
              on_step: Callable[[int, Entities, dict[str, Any]], None] | None = None,
              scales: Sequence[float] | None = None, cams: Sequence[torch.Tensor] | None = None,
              hold: float = 0.0) -> list[dict[str, Any]]:
        """``steps`` predicted frames from the entities ``state`` of the real frame ``image``.

        ``copy_from`` says what G copies from at each step: the previous prediction and the
        entities there (the paper), or the real frame and the entities as found in it.
        ``on_step(k, state, out)`` sees every step (the losses use it). ``scales[k-1]`` scales
        step k's motion from the input frame's boxes (model.fit_motion; copy_from input only);
        ``cams[k-1]`` is the camera's motion H^k from ``image`` to step k (model.camera); at step k an entity
        whose drawn box moved less than k x ``hold`` px is drawn where it was (model.hold_below).
        """
        real, first = image, state
        outs = []
        for k in range(1, steps + 1):
            if self.cfg.copy_from == "input":
                # Every step draws from the same frame and entities: G's input masks and inpainting are
                # computed at the first (and where the camera moves, at every step: see step).
                state, out = self.step(real, state, source=first, scale=1.0 if scales is None else scales[k - 1],
                                       cam=None if cams is None else cams[k - 1], hold=hold * k,
                                       drawn=outs[0] if outs else None)
            else:
                state, out = self.step(image, state)
            if on_step is not None:
                on_step(k, state, out)
            image = out["I_hat"]
            outs.append(out)
        return outs

    def _future_targets(self, dets: Sequence[Detections], pred: Entities) -> dict[str, torch.Tensor]:
        """x_seg, p_seg of a real future frame's detections, associated with the predicted entities."""
        b, n = pred.valid.shape
        p = self.cfg.dynamics.patch_size
        # Targets are data, in float32 even where D ran under bf16 autocast (precision: bf16-mixed).
        t_boxes = torch.zeros_like(pred.boxes, dtype=torch.float32)
        # D predicts no features: no feature targets
        t_feats = None if self._carried else torch.zeros_like(pred.feats, dtype=torch.float32)
        t_masks = torch.zeros_like(pred.masks, dtype=torch.float32)
        matched = torch.zeros_like(pred.valid)
        for i, d in enumerate(dets):
            if self.cfg.target_min_score > 0:
                keep = torch.nonzero(d.scores.detach() >= self.cfg.target_min_score).flatten()
                d = Detections(boxes=d.boxes[keep], scores=d.scores[keep], masks=d.masks[keep],
                               features=d.features[keep])
            det_boxes = xyxy_to_cxcywh(d.boxes.float(), self.image_size)
            idx = associate(pred.boxes[i, :, :2], pred.valid[i], det_boxes[:, :2], self.cfg.association,
                            self.cfg.gate if self.cfg.association == "hungarian" else None)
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

    def _oracle_targets(self, real: torch.Tensor, gt: dict[str, torch.Tensor], t: int, order: torch.Tensor
                        ) -> dict[str, torch.Tensor]:
        """The oracle's x_seg, p_seg: the tracked objects' own ground truth on clip frame ``t``."""
        with torch.no_grad():
            ent, _ = self.encode_gt(real, gt, t, order)
        return {"boxes": ent.boxes, "feats": ent.feats, "masks": ent.masks, "matched": ent.valid}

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
        k_steps = frames.shape[1] - context
        use_seg = targets is not None and lc.c2 > 0 and not self.cfg.freeze_segmenter
        b = frames.shape[0]
        if self.oracle:
            if gt is None or "masks" not in gt:
                raise ValueError("opa-oracle trains on ground-truth boxes and masks; the clips have none")
            state, order = self.encode_gt(frames[:, c0], gt, c0)
            hom = None
            if c0:
                with torch.no_grad():
                    state, hom = self._start(state, self.encode_gt(frames[:, c0 - 1], gt, c0 - 1, order)[0],
                                             frames[:, c0 - 1], frames[:, c0], order)
            seg = self.segmenter.losses(frames[:, c0], targets[c0]) if use_seg else {}
            cams = self._cams(hom, k_steps)

            def oracle_at(k: int, pred: Entities) -> dict[str, torch.Tensor]:
                return self._oracle_targets(frames[:, c0 + k], gt, c0 + k, order)
            targets_at = self._in_camera(oracle_at, cams)
        else:
            state, seg = self.encode(frames[:, c0], targets[c0] if use_seg else None,
                                     before=frames[:, c0 - 1] if c0 else None)
            hom = None
            if c0 and self._movers:
                state = self._measured(state)
            elif c0:
                state, hom = self._start(state, self._earlier_entities(frames[:, c0 - 1]), frames[:, c0 - 1],
                                         frames[:, c0])
            cams = self._cams(hom, k_steps)
            # The real future frames' detections only pick targets: one batched pass, no gradient; with
            # model.movers each with what moved since the frame before (as a stage-1 cache holds them).
            future = self.segmenter.detect_targets(frames[:, context:].flatten(0, 1)) if k_steps else []
            if k_steps:
                future = self.with_movers(future, frames[:, c0:-1].flatten(0, 1), frames[:, context:].flatten(0, 1))

            def found_at(k: int, pred: Entities) -> dict[str, torch.Tensor]:
                return self._future_targets([future[i * k_steps + (k - 1)] for i in range(b)], pred)
            targets_at = self._tracked(self._in_camera(found_at, cams), state)
        seg_terms = [seg] if seg else []
        if use_seg and lc.seg_frames == "all":
            seg_terms += [self.segmenter.losses(frames[:, c0 + k], targets[c0 + k]) for k in range(1, k_steps + 1)]
        terms, outs = self.prediction_losses(frames[:, c0:], state, targets_at, cams)
        terms["L_seg"] = torch.stack([s["L_seg"] for s in seg_terms]).mean() if seg_terms else frames.new_zeros(())
        for name in ("L_cls", "L_box", "L_mask", "L_obj", "L_reg"):
            if seg_terms:
                terms[name] = torch.stack([s[name] for s in seg_terms]).mean()
        terms["L"] = terms["L"] + lc.c2 * terms["L_seg"]
        return terms, outs

    def cached_losses(self, frames: torch.Tensor, objects: FrameObjects, context: int = 1
                      ) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
        """L_pred + c1 L_con (Eqs. 10, 2) from objects found once (stage 1 of the staged schedule).

        The same rollout and targets as :meth:`losses`, with the segmenter's outputs read from
        the cache instead of computed: entities from frame 0's objects, targets from frame k's
        (associated by box centroids, or, for the oracle, the same ground-truth object).
        No Mask R-CNN pass, so only D and G learn.
        """
        state, order, hom = self._cached_entities(objects, context, frames)
        cams = self._cams(hom, frames.shape[1] - context)
        return self.prediction_losses(frames[:, context - 1:], state,
                                      self._cached_targets(objects.since(context - 1), order, state, cams), cams)

    def _tracked(self, found_at: Callable[[int, Entities], dict[str, torch.Tensor]], start: Entities
                 ) -> Callable[[int, Entities], dict[str, torch.Tensor]]:
        """``found_at`` (detections associated with the entities it is given) as model.targets says: with D's
        predicted entities, or (tracked) with the entities where their targets were a step before, starting
        from ``start``, the input frame's, or (extrapolated) there moved on by their last step's motion; an
        entity whose object was not found keeps its last box. Steps must come in order 1, 2, ..."""
        if self.cfg.targets == "predicted":
            return found_at
        last = start.boxes.detach().float()
        before = last  # the boxes a step before ``last``: their difference is the velocity extrapolated

        def targets_at(k: int, pred: Entities) -> dict[str, torch.Tensor]:
            nonlocal last, before
            ref = last
            if self.cfg.targets == "extrapolated":
                ref = torch.cat([2 * last[..., :2] - before[..., :2], last[..., 2:]], -1)
            tgt = found_at(k, replace(pred, boxes=ref))
            # An object not found keeps its last box and, from there, no velocity: a lost target is not sent on.
            before, last = last, torch.where(tgt["matched"][..., None], tgt["boxes"].float(), last)
            return tgt
        return targets_at

    def _cached_targets(self, objects: FrameObjects, order: torch.Tensor | None, start: Entities,
                        cams: list[torch.Tensor] | None = None) -> Callable[[int, Entities], dict[str, torch.Tensor]]:
        """``targets_at(k, predicted)`` of :meth:`prediction_losses` from cached frame k's objects: the
        detections associated with the entities (:meth:`_tracked`), or the oracle's same ground-truth
        objects; ``start`` are the entities of the input frame, ``cams`` the camera's motion (model.camera)."""
        if self.oracle:
            assert order is not None

            def oracle_at(k: int, pred: Entities) -> dict[str, torch.Tensor]:
                ent = _slots(objects, k, order, self.image_size, self.cfg.dynamics.patch_size, self._shape)
                return {"boxes": ent.boxes, "feats": ent.feats, "masks": ent.masks, "matched": ent.valid}
            return self._in_camera(oracle_at, cams)

        def found_at(k: int, pred: Entities) -> dict[str, torch.Tensor]:
            return self._future_targets(objects.detections(k), pred)
        return self._tracked(self._in_camera(found_at, cams), start)

    def dynamics_losses(self, objects: FrameObjects, context: int = 1, frames: torch.Tensor | None = None
                        ) -> dict[str, torch.Tensor]:
        """c1 L_con (Eq. 2) alone, over D's rollout along the cached clip: the dynamics stage.

        D rolls the entities of cached frame 0 forward through every later clip frame, each
        step's prediction feeding the next, against that frame's associated detections (or the
        oracle's ground truth); G renders nothing, so a step costs D alone. ``L_con_box_static``
        is the box term of holding every box where it was found: what D has to beat. With
        model.camera the clip's ``frames`` give the camera's motion (the dynamics stage's batches,
        which hold none, cannot: it refuses).
        """
        lc = self.cfg.loss
        state, order, hom = self._cached_entities(objects, context, frames)
        first = state
        cams = self._cams(hom, objects.boxes.shape[1] - context)
        targets_at = self._cached_targets(objects.since(context - 1), order, state, cams)
        box, patch, static = [], [], []
        for k in range(1, objects.boxes.shape[1] - context + 1):
            state = self.advance(state)
            tgt = targets_at(k, state)
            b, p = _consistency(state, tgt, lc.box_loss, self._carried)
            box.append(b)
            patch.append(p)
            with torch.no_grad():
                static.append(_box_term(first.boxes, tgt, lc.box_loss))
        terms = {"L_con_box": torch.stack(box).mean(), "L_con_patch": torch.stack(patch).mean(),
                 "L_con_box_static": torch.stack(static).mean()}
        terms["L_con"] = lc.con_box * terms["L_con_box"] + lc.con_patch * terms["L_con_patch"]
        terms["L"] = lc.c1 * terms["L_con"]
        return terms

    def cached_rollout(self, image: torch.Tensor, objects: FrameObjects, steps: int, context: int = 1,
                       motion_scale: float | None = None, history: torch.Tensor | None = None
                       ) -> list[dict[str, Any]]:
        """:meth:`rollout` with the input frame's (clip frame ``context`` - 1) objects read from a stage-1 cache;
        ``history`` (the context frames before it) only for model.camera."""
        frames = None if history is None else torch.cat([history, image[:, None]], 1)
        state, _, hom = self._cached_entities(objects, context, frames)
        return self._roll(image, state, steps, scales=self._scales(steps, motion_scale), cams=self._cams(hom, steps),
                          hold=self.cfg.hold_below)

    def _cached_entities(self, objects: FrameObjects, context: int = 1, frames: torch.Tensor | None = None
                         ) -> tuple[Entities, torch.Tensor | None, torch.Tensor | None]:
        """Entities of cached frame ``context`` - 1 as :meth:`encode` (top N by score) or :meth:`encode_gt`
        (largest N visible objects, whose slots it also returns) would make them, with the motion observed
        from the frame before when there is one; and with model.camera and the clip's ``frames`` the
        camera's motion between those two frames (else None)."""
        t = context - 1
        order = None
        if not self.oracle:
            # What a cache found by motion in the input frame (model.movers) is an entity only where a rollout
            # sees the frame before it too (context > 1), and then the motion it measured is every entity's.
            now = objects.detections(t)
            if self._movers and t:
                return self._measured(self._entities_of(now)), None, None
            state = self._entities_of([movers_lib.without_movers(d) for d in now])
            earlier = self._entities_of(objects.detections(t - 1)) if t else None
        else:
            valid = torch.arange(objects.boxes.shape[2], device=objects.boxes.device)[None] < objects.count[:, :1]
            order = largest_visible({"boxes": objects.boxes, "visible": objects.scores > 0, "valid": valid},
                                    t, self.cfg.entities)
            p, r = self.cfg.dynamics.patch_size, self._shape
            state = _slots(objects, t, order, self.image_size, p, r)
            earlier = _slots(objects, t - 1, order, self.image_size, p, r) if t else None
        if earlier is None:
            return state, order, None
        if self.cfg.camera != "still" and frames is None:
            raise ValueError("model.camera needs the context frames to see the camera's motion; the dynamics "
                             "stage reads none (set staged.dynamics_share=0 or model.camera=still)")
        if frames is None:
            return self.observe_velocity(state, earlier, order), order, None
        state, hom = self._start(state, earlier, frames[:, t - 1], frames[:, t], order)
        return state, order, hom

    def prediction_losses(self, frames: torch.Tensor, state: Entities,
                          targets_at: Callable[[int, Entities], dict[str, torch.Tensor]],
                          cams: list[torch.Tensor] | None = None
                          ) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
        """L_pred (Eq. 10) and c1 L_con (Eq. 2) of a rollout from the entities ``state`` of frame 0.

        ``targets_at(k, predicted)`` gives x_seg, p_seg of real frame k for the predicted
        entities (``boxes``, ``feats``, ``masks``, ``matched``). The foreground term of
        L_pred is the squared error over the pixels under the targets' masks u, divided by
        their area (a mean over the whole image would let alpha weigh next to nothing).
        """
        lc = self.cfg.loss
        parts: dict[str, list[torch.Tensor]] = {"L_pred": [], "L_con": [], "L_fg": [], "L_con_box": [],
                                                "L_con_patch": []}
        if lc.ssim > 0:
            parts["L_ssim"] = []

        def on_step(k: int, pred: Entities, out: dict[str, Any]) -> None:
            real = frames[:, k]
            tgt = targets_at(k, pred)
            # u: the associated objects' binary masks in the image (Eq. 10).
            m = tgt["matched"].float()[:, :, None, None, None]
            pasted = paste(tgt["masks"].flatten(0, 1)[:, None], tgt.get("image_boxes", tgt["boxes"]).flatten(0, 1),
                           real.shape[-2:])
            u = ((pasted.view(*tgt["masks"].shape[:2], 1, *real.shape[-2:]) * m).sum(1) > 0.5).float()
            fg = ((u * (out["I_hat"] - real)) ** 2).sum() / (u.sum() * real.shape[1]).clamp(min=1.0)
            parts["L_fg"].append(fg)
            pred_loss = F.mse_loss(out["I_hat"], real) + F.mse_loss(out["I_un"], real) + lc.alpha * fg
            if lc.ssim > 0:
                parts["L_ssim"].append(1.0 - _ssim(out["I_hat"], real))
                pred_loss = pred_loss + lc.ssim * parts["L_ssim"][-1]
            parts["L_pred"].append(pred_loss)
            box, patch = _consistency(pred, tgt, lc.box_loss, self._carried)
            parts["L_con_box"].append(box)
            parts["L_con_patch"].append(patch)
            parts["L_con"].append(lc.con_box * parts["L_con_box"][-1] + lc.con_patch * parts["L_con_patch"][-1])
            out["target"] = tgt

        outs = self._roll(frames[:, 0], state, frames.shape[1] - 1, on_step, cams=cams)
        zero = frames.new_zeros(())
        terms = {k: torch.stack(v).mean() if v else zero for k, v in parts.items()}
        terms["L"] = terms["L_pred"] + lc.c1 * terms["L_con"]
        return terms, outs


def _ssim(pred: torch.Tensor, real: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two (B, 3, H, W) images in [0, 1], in float32 whatever the autocast (its variances are
    differences of small squares), as opa.evaluation scores it (torchmetrics' defaults)."""
    from torchmetrics.functional.image import structural_similarity_index_measure

    with torch.autocast(pred.device.type, enabled=False):
        return structural_similarity_index_measure(pred.float(), real.float(), data_range=1.0)


def _consistency(pred: Entities, tgt: dict[str, torch.Tensor], box_loss: str = "l2", carried: bool = False
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """L_con's two terms (Eq. 2) over the entities with an associated target: the squared box error
    ||x_dyn - x_seg||^2 (``box_loss`` l1: the absolute error) and the masked-feature error
    ||m_dyn f_dyn - m_seg f_seg||^2 (a mean per element); where D ``carried`` the features unchanged
    (dynamics.features: carry) the mask error ||m_dyn - m_seg||^2."""
    w = tgt["matched"].float()
    denom = w.sum().clamp(min=1.0)
    if not carried:
        patch_err = ((pred.masks[:, :, None] * pred.feats - tgt["masks"][:, :, None] * tgt["feats"]) ** 2
                     ).mean(dim=(2, 3, 4))
    else:  # features carried (dynamics.features: carry): the masks are what D predicts of the patch
        patch_err = ((pred.masks - tgt["masks"]) ** 2).mean(dim=(2, 3))
    return _box_term(pred.boxes, tgt, box_loss), (patch_err * w).sum() / denom


def _box_term(boxes: torch.Tensor, tgt: dict[str, torch.Tensor], box_loss: str = "l2") -> torch.Tensor:
    """L_con's box term alone (see :func:`_consistency`) for boxes (B, N, 4)."""
    w = tgt["matched"].float()
    diff = boxes - tgt["boxes"]
    box_err = (diff.abs() if box_loss == "l1" else diff ** 2).sum(-1)
    return (box_err * w).sum() / w.sum().clamp(min=1.0)


def _slots(objects: FrameObjects, t: int, order: torch.Tensor, image_size: int, patch: int, shape: int = 0
           ) -> Entities:
    """Entities from fixed object slots ``order`` (B, N; -1 empty) of cached frame ``t`` (the oracle's):
    patch masks at ``patch``, and with ``shape`` also at that resolution (select_entities' ``shapes``)."""
    boxes, vis = _slot_boxes(objects.boxes[:, t].float(), objects.scores[:, t] > 0, order, image_size)
    feats = _take(objects.feats[:, t], order).float() * vis[..., None, None, None]
    stored = _take(objects.masks[:, t], order).float() * vis[..., None, None]
    b, n = order.shape
    masks = patch_mask(stored.flatten(0, 1), patch).view(b, n, patch, patch)
    shapes = patch_mask(stored.flatten(0, 1), shape).view(b, n, shape, shape) if shape else None
    return Entities(boxes, feats, masks, vis, vis.float(), shapes=shapes)
