"""The model's settings (``model.*``): how many entities, where they come from, how their targets are found,
what G copies from, and the parts' own configs."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from opa.config import option
from opa.model.dynamics import DynamicsConfig
from opa.model.generator import GeneratorConfig
from opa.model.losses import LossConfig
from opa.segmenter.model import SegmenterConfig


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
        True, "do no harm: at each predicted step where the last validation's MSE was not below copy-last's (every "
        "step where it had one clip: no evidence a win carries over), the "
        "predicted frame is the input frame (boxes and masks stay D's); which steps is saved with the model, said "
        "at every validation, by opa predict and in every evaluation, which scores the model both guarded and as "
        "trained. A checkpoint without that record (trained before it, or with this off) guards no step")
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
        "(validation, so best.ckpt and model.fallback judge the held drawing; evaluation; opa predict): "
        "training's steps draw D's own boxes, so L_pred's gradient reaches every box D moves, however little. "
        "D's own state is unchanged. 0: off. Needs copy_from: input")
    copy_from: Literal["previous", "input"] = option(
        "previous", "the frame G copies background and object pixels from at each step: previous = the previous "
        "predicted frame (Eq. 7 read literally, the paper); input = the last real frame, with the objects' boxes "
        "and masks in it, so blur does not compound over the rollout")

    def __post_init__(self) -> None:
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
