"""What a training run is, as data: the config of ``opa train`` and the model a ``TrainConfig`` names.

These sit below the training loop (:mod:`opa.training.train`) and the readers of its results
(:mod:`opa.training.checkpoint`, :mod:`opa.evaluation`, :mod:`opa.predict`), so that reading a model never
imports Lightning's training code.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

from opa.baselines.nofactor import NoFactor, NoFactorConfig
from opa.baselines.simvp import SimVP, SimVPConfig
from opa.config import option
from opa.data.clips import ClipConfig
from opa.model.opa import OPA, ModelConfig
from opa.runtime import RunConfig
from opa.segmenter.config import PretrainSegConfig


@dataclass
class OptimConfig:
    lr_dynamics: float = option(1e-3, "Adam learning rate of D (the authors: 1e-3)")
    lr_generator: float = option(1e-3, "Adam learning rate of G (the authors: 1e-3)")
    lr_segmenter: float = option(1e-4, "Adam learning rate of the segmenter in joint training")
    decay: float = option(0.99, "learning rates multiply by this each epoch (the authors: 0.99)")
    ema: float = option(
        0.0, "decay of an exponential moving average of the weights, updated after every optimiser step: validation, "
        "best.ckpt and last.ckpt hold the average (opa.training.ema), the optimiser goes on from the current "
        "weights; 0: off (the model is the last step's weights)")
    anneal: float = option(
        0.0, "the last fraction of the run's training time (max_minutes after caching; else of max_steps) over which "
        "every learning rate falls linearly to zero, so the run ends on settled weights rather than wherever its "
        "last steps left them (budgeted training: Li et al., ICLR 2020); 0: off")
    grad_clip: float = option(
        10.0, "gradient norm clip, applied to each parameter group (D, G, segmenter) on its own: one norm over "
        "all would let the segmenter's gradients, hundreds of times D's and G's, shrink theirs; 0 turns it off")

    def __post_init__(self) -> None:
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"optim.ema must be in [0, 1) (0: off), got {self.ema}")
        if not 0.0 <= self.anneal <= 1.0:
            raise ValueError(f"optim.anneal must be in [0, 1] (0: off), got {self.anneal}")


@dataclass
class CacheConfig:
    """What the staged schedule caches of the segmenter's outputs (``staged.cache``; built by
    ``opa.training.cache``, which re-exports it)."""

    every: int | None = option(None, "cache every k-th frame of a video (clip starts and strides must be multiples "
                                     "of k); unset: the largest k the training and validation clips allow")
    batch_size: int = option(16, "frames per segmenter pass while caching")
    splits: tuple[str, ...] = option(("train", "val"), "splits cached (stage 1 trains on the first, validates on the second)")
    max_share: float | None = option(
        None, "caching stops after this share of max_minutes (at the end of a video), and the cached stages train "
        "on the videos cached by then; a later run with the same segmenter goes on caching. Unset: cache all")
    bf16: bool | Literal["auto"] = option(
        False, "run the segmenter under bfloat16 autocast while caching: about 2.5 x faster on a CPU with bf16 "
        "units (bench/segmenter.py), slower on one without; auto: where the machine has them. The cached arrays "
        "stay float32/float16")
    window: int = option(
        0, "cached frames a training video holds at most (0: all the clips can read): the window of that many "
        "consecutive cached frames where the flow saw most move (the pseudo labels' masks, summed), the first one "
        "where nothing moved. With max_share bounding the time, a cache of long recordings then holds as many "
        "videos, hence as many falls, as one of short ones, rather than a few videos' resting tails")

    def __post_init__(self) -> None:
        if self.window < 0:
            raise ValueError(f"staged.cache.window is a number of cached frames, at least 0, got {self.window}")


@dataclass
class StagedConfig:
    """The staged schedule on the segmenter's outputs computed once (the cache): the dynamics stage trains D
    alone on them, stage 1 trains D and G on them, stage 2 is joint."""

    share: float = option(0.7, "share of max_minutes (or of max_steps) that the cached stages (the dynamics stage "
                               "and stage 1) take, cache building included; stage 2 (the paper's joint training) "
                               "gets the rest")
    dynamics_share: float = option(
        0.0, "share of the training time after caching (or of max_steps) that the dynamics stage takes first: D "
        "alone learns L_con along cached clips, no frame rendered, so it takes many more steps than stage 1 in "
        "the same time; 0: no dynamics stage. It comes out of the cached stages' share")
    dynamics_batch_size: int = option(16, "clips per dynamics-stage step")
    dynamics_horizon: int = option(3, "predicted steps of a dynamics-stage clip (its stride and starts are clips')")
    epochs: int = option(2, "epochs of each cached stage when neither max_minutes nor max_steps bounds the run")
    epoch_steps: int = option(50, "steps in a stage-1 epoch (validation, checkpoint and learning-rate decay "
                                   "happen once an epoch)")
    batch_size: int | None = option(None, "clips per stage-1 step (unset: batch_size)")
    cache: CacheConfig = field(default_factory=CacheConfig)

    def __post_init__(self) -> None:
        if not 0.0 <= self.share <= 1.0:
            raise ValueError(f"staged.share must be in [0, 1], got {self.share}")
        if not 0.0 <= self.dynamics_share <= self.share:
            raise ValueError(f"staged.dynamics_share must be in [0, staged.share = {self.share}], got "
                             f"{self.dynamics_share}")
        if self.dynamics_batch_size < 1 or self.dynamics_horizon < 1:
            raise ValueError(f"staged.dynamics_batch_size and dynamics_horizon must be positive, got "
                             f"{self.dynamics_batch_size}, {self.dynamics_horizon}")
        if self.epoch_steps < 1:
            raise ValueError(f"staged.epoch_steps must be positive, got {self.epoch_steps}")


METHODS = ("opa", "opa-oracle", "nofactor", "nofactor-gt", "simvp")


@dataclass
class TrainConfig(RunConfig):
    method: Literal["opa", "opa-oracle", "nofactor", "nofactor-gt", "simvp"] = option(
        "opa", "what is trained: OPA, OPA on ground-truth objects (the upper bound needing annotations), "
        "the no-factor baseline, no-factor given the input frame's ground-truth boxes, or simvp (a SimVP-style "
        "pixel predictor, Gao et al. 2022). nofactor checkpoints from before its residual decoder do not load")
    schedule: Literal["staged", "joint"] = option(
        "staged", "staged: D and G first learn on the segmenter's cached outputs (thousands of cheap steps), then "
        "joint training (staged.*); joint: the paper's schedule, every step through Mask R-CNN")
    staged: StagedConfig = field(default_factory=StagedConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    nofactor: NoFactorConfig = field(default_factory=NoFactorConfig)
    simvp: SimVPConfig = field(default_factory=SimVPConfig)
    clips: ClipConfig = field(default_factory=lambda: ClipConfig(starts="random"))
    val_clips: ClipConfig = field(default_factory=ClipConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    pretrain: PretrainSegConfig = field(default_factory=PretrainSegConfig)
    camera_auto: float | None = option(
        0.5, "where pseudo-labelling saw the camera move (camera: auto) in at least this share of the training "
        "split's frame pairs, OPA trains with the camera model: model.camera=homography, two context frames, D told "
        "the observed motion (model.dynamics.velocity), said in one line, or why not; null: as configured")
    max_epochs: int = option(30, "epochs over the training clips, where max_steps is unset")
    max_steps: int = option(-1, "stop after this many steps, however many epochs they take (-1: no limit: max_epochs)")
    max_minutes: float | None = option(None, "stop after this much wall time (checkpoint kept)")
    batch_size: int = option(4, "clips per step")
    log_images: int = option(4, "val clips drawn (input, truth, prediction) each epoch")
    strategy: str = option("auto", "Lightning strategy, e.g. ddp, ddp_spawn")

    def __post_init__(self) -> None:
        # One resolution everywhere: the clips are what the segmenter sees.
        for c in (self.clips, self.val_clips):
            if c.size != self.model.segmenter.image_size:
                raise ValueError(f"clip size {c.size} must equal model.segmenter.image_size "
                                 f"{self.model.segmenter.image_size}")
        # Earlier context frames give OPA's entities their observed motion, which only a second-order D reads.
        if self.method in ("opa", "opa-oracle") and self.clips.context > 1 and not self.model.dynamics.velocity:
            raise ValueError(f"clips.context {self.clips.context} starts D from the motion observed between the "
                             f"context frames, which only a D with model.dynamics.velocity=true reads; set it")
        # The camera's motion is seen between two context frames, in training and validation alike.
        if self.method in ("opa", "opa-oracle") and self.model.camera != "still":
            if min(self.clips.context, self.val_clips.context) < 2:
                raise ValueError(f"model.camera {self.model.camera} sees the camera's motion between two context "
                                 f"frames: set clips.context and val_clips.context to 2 or more")
            if self.schedule == "staged" and self.staged.dynamics_share > 0:
                raise ValueError("model.camera: the dynamics stage reads no frames, so it cannot see the camera's "
                                 "motion; set staged.dynamics_share=0")


def resolve_camera(cfg: TrainConfig, moved_share: float | None) -> tuple[TrainConfig, str | None]:
    """``cfg`` with the camera model where ``camera_auto`` asks for it (the training split's camera moved in
    ``moved_share`` of its frame pairs), and the line that says so, or why not; (cfg, None) where nothing applies."""
    if (cfg.camera_auto is None or moved_share is None or moved_share < cfg.camera_auto
            or not uses_segmenter(cfg) or cfg.model.camera != "still"):
        return cfg, None
    seen = (f"the camera moved in {moved_share:.0%} of the training split's frame pairs (pseudo labels, camera: "
            f"auto)")
    why_not = ("model.movers measures motion in the image, the camera's with it" if cfg.model.movers else
               "the dynamics stage reads no frames to see the camera in" if
               cfg.schedule == "staged" and cfg.staged.dynamics_share > 0 else
               "model.copy_from is not input" if cfg.model.copy_from != "input" else None)
    if why_not:
        return cfg, f"{seen}, but the camera model is not used: {why_not} (camera_auto=null to silence this)"
    context = max(2, cfg.clips.context)

    def widened(c: ClipConfig) -> ClipConfig:
        # The same input frame: a fixed start moves back by the frames added before it, where the clip allows.
        start = c.start - (context - c.context) * c.stride if c.starts == "fixed" else c.start
        return replace(c, context=context, start=max(0, start))

    model = replace(cfg.model, camera="homography", dynamics=replace(cfg.model.dynamics, velocity=True))
    out = replace(cfg, model=model, clips=widened(cfg.clips), val_clips=widened(cfg.val_clips))
    return out, (f"{seen}: training with model.camera=homography and {context} context frames, D told the observed "
                 f"motion (camera_auto; camera_auto=null trains as configured)")


def uses_segmenter(cfg: TrainConfig) -> bool:
    return cfg.method in ("opa", "opa-oracle")


def uses_ground_truth(cfg: TrainConfig) -> bool:
    """The annotated baselines read the clips' ground truth (in training too); OPA never does."""
    return cfg.method in ("opa-oracle", "nofactor-gt")


def build_model(cfg: TrainConfig, load_init: bool = True) -> OPA | NoFactor | SimVP:
    """The network ``cfg.method`` names; each has ``rollout(image, steps, gt)`` and ``losses(frames, targets, gt)``."""
    if uses_segmenter(cfg):
        model: OPA | NoFactor | SimVP = OPA(cfg.model, oracle=cfg.method == "opa-oracle", load_init=load_init)
    elif cfg.method == "simvp":
        # It reads the clips' context frames and is built for their horizon K (it predicts on past K recursively).
        model = SimVP(cfg.simvp, cfg.clips.size, context=cfg.clips.context, horizon=cfg.clips.horizon)
    else:
        model = NoFactor(cfg.nofactor, cfg.clips.size, with_boxes=cfg.method == "nofactor-gt")
    model.method = cfg.method  # type: ignore[assignment]
    model.needs_gt = uses_ground_truth(cfg)  # type: ignore[assignment]
    return model
