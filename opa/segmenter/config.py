"""What a segmenter pre-training is, as data: the config of ``opa pretrain-seg`` and its self-training rounds.

Read by :mod:`opa.segmenter.pretrain` (the loop) and by the training config, whose ``pretrain`` section it is.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from opa.config import option
from opa.data.augment import AugmentConfig
from opa.runtime import RunConfig
from opa.segmenter.model import SegmenterConfig


@dataclass
class SelfTrainConfig:
    """Self-training rounds after the first (``opa pretrain-seg --rounds K``), beyond the paper (after MOD-UV)."""

    score: float = option(0.8, "a detection of the last round's segmenter joins the next round's labels at or "
                               "above this score")
    overlap: float = option(0.3, "... and when no motion mask covers more than this share of it (it is then an "
                                 "object motion never showed, usually a static one)")
    every: int = option(2, "label every k-th training frame; the next round trains on those frames only, so no "
                           "frame teaches that an unlabelled static object is background")
    steps: int | None = option(None, "steps of each later round, fine-tuning the last round's weights (unset: steps)")
    frames: Literal["steps", "all"] | int = option(
        "steps", "frames labelled, evenly spaced over the training videos (train_videos' only): steps = as many as "
        "the next round's steps read (steps x batch_size x devices; it trains on the labelled frames only, so more "
        "would never be seen), all, or a number")

    def __post_init__(self) -> None:
        if not 0 < self.score <= 1 or not 0 <= self.overlap <= 1 or self.every < 1:
            raise ValueError(f"self_train: 0 < score <= 1, 0 <= overlap <= 1 and every >= 1 needed, got "
                             f"{self.score}, {self.overlap}, {self.every}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"self_train.steps must be >= 1, got {self.steps}")
        if self.frames not in ("steps", "all") and not (isinstance(self.frames, int) and self.frames >= 1):
            raise ValueError(f"self_train.frames must be steps, all or a positive number, got {self.frames!r}")


@dataclass
class PretrainSegConfig(RunConfig):
    segmenter: SegmenterConfig = field(default_factory=SegmenterConfig)
    rounds: int = option(1, "training rounds: 1 is the paper (motion labels only); each further round adds the "
                            "last round's confident detections that no motion mask covers (self_train.*)")
    self_train: SelfTrainConfig = field(default_factory=SelfTrainConfig)
    # Beyond the paper: mirrored and colour-jittered training frames (opa.data.augment); all 0 (off) by default.
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    steps: int = option(1500, "optimisation steps (the authors: 3000 at batch 2)")
    max_minutes: float | None = option(
        None, "wall-time budget of the training steps, all rounds together (shared in proportion to each round's "
        "steps; AP scoring and self-labelling not counted): a round stops at its steps or its share, whichever "
        "comes first, so a slower machine trains fewer steps instead of overrunning. Unset: steps only")
    batch_size: int = option(4, "images per step")
    optimizer: Literal["sgd", "adam"] = option("adam", "adam (AdamW), or sgd with momentum 0.9 (Detectron2's)")
    lr: float = option(3e-4, "peak learning rate (the authors: SGD 2.5e-4 from COCO weights)")
    grad_clip: float = option(10.0, "gradient norm clip (a random-init Mask R-CNN's first steps are violent); 0: off")
    skip_empty: bool = option(True, "train only on frames with a pseudo mask (Detectron2's default, as the authors')")
    weight_decay: float = option(1e-4, "weight decay")
    warmup_steps: int = option(100, "linear warm-up, then cosine decay to lr_end x lr")
    lr_end: float = option(0.0, "the share of lr the cosine ends at (0: it decays to 0; 1: lr held after warm-up)")
    schedule: Literal["steps", "budget"] = option(
        "steps", "how far the cosine decay has gone: steps = the share of the round's steps taken; budget = that or "
        "the share of its max_minutes spent, whichever is larger, so a round the time bound stops early still "
        "ends at learning rate 0 rather than wherever its cosine was (budgeted training: Li et al., ICLR 2020)")
    train_videos: int | None = option(None, "pre-train on the first N training videos only (the paper: a small set)")
    val_every: int = option(250, "steps between validations (pseudo-label loss on val) and checkpoints")
    eval_split: str = option("test", "split scored against ground truth after training")
    eval_every: int = option(2, "score every k-th frame of the eval split")
    eval_frames: int = option(
        0, "at most this many of those frames scored, evenly spaced over the split's videos (0: all of them). "
        "Scoring is not training time: on 200 videos of 32 frames the 640 test frames took about 1.5 min per "
        "scoring, three times a pre-training, so more data cost the quickstart minutes no bound held")
    viz: int = option(6, "test frames drawn before/after training (the paper's Fig. 5)")
    curve_every: int = option(0, "every this many steps, mask AP50 on curve_frames eval frames into OUT/ap_curve.json "
                                 "(AP against steps and minutes, to choose a step budget); 0: off")
    curve_frames: int = option(100, "eval-split frames (evenly spaced) scored for the AP curve")
    curve_data: str | None = option(
        None, "another data set (a look training never sees) whose eval split the AP curve scores too, as 'other'")

    def __post_init__(self) -> None:
        if self.eval_frames < 0:
            raise ValueError(f"eval_frames must be >= 0 (0: all), got {self.eval_frames}")
        if self.curve_every < 0 or self.curve_frames < 1:
            raise ValueError(f"curve_every must be >= 0 and curve_frames >= 1, got {self.curve_every}, "
                             f"{self.curve_frames}")
        if self.rounds < 1:
            raise ValueError(f"rounds must be >= 1, got {self.rounds}")
        if self.max_minutes is not None and self.max_minutes <= 0:
            raise ValueError(f"max_minutes must be positive (or unset), got {self.max_minutes}")
        if not 0 <= self.lr_end <= 1:
            raise ValueError(f"lr_end must be in [0, 1], got {self.lr_end}")
        if self.schedule not in ("steps", "budget"):
            raise ValueError(f"schedule must be steps or budget, got {self.schedule!r}")
