"""``opa train``: segmenter, dynamics and generator trained jointly (paper, Eq. 11).

Lightning runs the loop: best and last checkpoints, ``--resume``, a progress
bar, TensorBoard and CSV logs of every loss term, predicted frames logged as
images, validation on the val split each epoch (MSE per predicted step
against copying the input frame), seeds, mixed precision and multi-device
training without code changes.
"""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any, Iterator

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler
from tqdm import tqdm

from opa import config as config_lib
from opa.io import read_torch_file
from opa.training.checkpoint import load_checkpoint, load_segmenter_weights  # noqa: F401 (re-exported)
from opa.data.clips import ClipConfig, ClipDataset, collate_clips, gt_since
from opa.data.coco import moving_share
from opa.evaluation.metrics import copy_last, mse_per_step
from opa.io import atomic_write_json, read_json, write_image
from opa.model.opa import OPA
from opa.motion.pseudo_labels import camera_moved_share
# The configs live below the training loop (opa.training.config); re-exported here for existing callers.
from opa.training.config import (METHODS, OptimConfig, StagedConfig, TrainConfig,  # noqa: F401
                                 build_model, resolve_camera, uses_ground_truth, uses_segmenter)
from opa.segmenter.config import PretrainSegConfig
from opa.runtime import with_machine_precision
from opa.training import calibrate
from opa.training.cache import CachedClips, build_cache, frame_objects
from opa.engine import AtomicCheckpointIO, lightning_log
from opa.training.ema import WeightEMA
from opa.segmenter.pretrain import label_file, pretrain_segmenter, training_seconds, warn_without_masks
from opa.viz import grid, to_uint8


class EpochSampler(Sampler[int]):
    """A shuffle fixed by (seed, epoch), so a resumed run sees the same order as an uninterrupted one.

    Lightning calls ``set_epoch`` each epoch; the dataset's random clip starts follow it too.
    ``length`` (default: the dataset's) makes an epoch that many clips, from as many
    shuffles in a row as it takes (stage 1's epochs of ``epoch_steps`` steps).
    """

    def __init__(self, dataset: ClipDataset | CachedClips, seed: int, length: int | None = None):
        self.dataset, self.seed, self.epoch = dataset, seed, 0
        self.length = length or len(dataset)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        self.dataset.set_epoch(epoch)

    def __len__(self) -> int:
        return self.length

    def __iter__(self) -> Iterator[int]:
        g = torch.Generator().manual_seed(self.seed * 100003 + self.epoch)
        order: list[int] = []
        while len(order) < self.length:
            order += torch.randperm(len(self.dataset), generator=g).tolist()
        return iter(order[: self.length])


class OPAModule(L.LightningModule):
    """Lightning's view of a model: the loss of a step, validation, optimiser, and the staged schedule.

    Under ``schedule: staged`` the run starts on the detection cache: in the dynamics stage
    (``stage == 0``, when ``staged.dynamics_share`` > 0) D alone learns L_con along cached
    clips (:meth:`OPA.dynamics_losses`), then in stage 1 D and G learn from rendered frames
    (:meth:`OPA.cached_losses`). At the first epoch boundary past a stage's budget the run
    moves on, at last to stage 2, the paper's joint step on real clips (:meth:`OPA.losses`).
    All stages share one trainer, so steps, logs, checkpoints and ``--resume`` run across
    the switches; the stage is saved in checkpoints.
    """

    def __init__(self, cfg: TrainConfig, load_init: bool = True):
        super().__init__()
        self.cfg = cfg
        self.save_hyperparameters({"config": config_lib.to_dict(cfg)})
        self.model = build_model(cfg, load_init)
        self.image_dir: Path | None = None
        self.stage = first_stage(cfg)
        self.stage1_epoch: int | None = 0 if self.stage == 1 else None  # the epoch stage 1 began
        self.stage2_epoch: int | None = None if self.stage < 2 else 0  # the epoch stage 2 began
        # Where each stage began: step and training seconds, for run.json's account of the budget.
        self.stage_starts: dict[int, dict[str, float]] = {}
        # (train, val) loaders per stage, set by train(); stages 0 and 1 read the cache.
        self.loaders: dict[int, tuple[DataLoader, DataLoader | None]] = {}
        # Training seconds at which stages 0 and 1 end, when max_minutes is set.
        self.stage_ends: dict[int, float] = {}
        # The training seconds of the run's budget (after caching), for optim.anneal; None: no time bound.
        self.train_seconds: float | None = None
        self.log_fn: Any = print
        self._val: dict[str, list[torch.Tensor]] = {}
        self._val_pics: list[np.ndarray] = []

    # ---- the schedule ------------------------------------------------------------------

    def _elapsed(self) -> float | None:
        return training_seconds(self.trainer)

    def _anneal(self) -> float:
        """optim.anneal's factor on every learning rate now: 1 until the last ``anneal`` of the run's training
        time (else of its max_steps), then falling linearly to 0 at its end; 1 when nothing bounds the run."""
        a = self.cfg.optim.anneal
        if a <= 0:
            return 1.0
        elapsed = self._elapsed()
        if self.train_seconds and elapsed is not None:
            done = elapsed / self.train_seconds
        elif self.cfg.max_steps > 0:
            done = self.global_step / self.cfg.max_steps
        else:
            return 1.0
        return min(1.0, max(0.0, 1.0 - done) / a)

    def _stage_over(self, stage: int) -> bool:
        """Cached stage ``stage``'s budget is spent: its share of the wall time, of the steps, or its epochs."""
        cfg = self.cfg
        elapsed = self._elapsed()
        if stage in self.stage_ends and elapsed is not None:
            return elapsed >= self.stage_ends[stage]
        if cfg.max_steps > 0:
            return self.global_step >= (cfg.staged.dynamics_share if stage == 0 else cfg.staged.share) * cfg.max_steps
        began = 0 if stage == 0 else (self.stage1_epoch or 0)
        return self.current_epoch - began >= cfg.staged.epochs

    def _say(self, message: str) -> None:
        """``log_fn`` on a line of its own: the progress bar is cleared first and drawn again after."""
        with tqdm.external_write_mode():
            self.log_fn(message)

    def _mark_stage(self) -> None:
        self.stage_starts.setdefault(self.stage, {"step": self.global_step, "seconds": self._elapsed() or 0.0})

    def train_dataloader(self) -> DataLoader:
        # Lightning asks for it at every epoch (reload_dataloaders_every_n_epochs=1): the stage switch point.
        self._mark_stage()
        while self.stage < 2 and self._stage_over(self.stage):
            self.stage += 1
            if self.stage == 1:
                self.stage1_epoch = self.current_epoch
                what = "stage 1 (D and G on the cache)"
            else:
                self.stage2_epoch = self.current_epoch
                what = "stage 2 (joint training)"
            self._say(f"{what} from step {self.global_step}, epoch {self.current_epoch}")
            self._mark_stage()
        return self.loaders[self.stage][0]

    def budget(self, total_steps: int) -> dict[str, dict[str, float]]:
        """How the run's training went, per stage: steps and seconds (this session's, after any resume)."""
        names = {0: "dynamics", 1: "stage1", 2: "joint"}
        starts = sorted(self.stage_starts.items())
        end = {"step": total_steps, "seconds": self._elapsed() or 0.0}
        out = {}
        for i, (stage, at) in enumerate(starts):
            nxt = starts[i + 1][1] if i + 1 < len(starts) else end
            out[names[stage]] = {"steps": int(nxt["step"] - at["step"]),
                                 "seconds": round(nxt["seconds"] - at["seconds"], 1)}
        return out

    def val_dataloader(self) -> DataLoader | list:
        return self.loaders[self.stage][1] or []

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["opa_stage"] = {"stage": self.stage, "stage1_epoch": self.stage1_epoch,
                                   "stage2_epoch": self.stage2_epoch, "starts": self.stage_starts}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        state = checkpoint.get("opa_stage", {"stage": 2, "stage2_epoch": 0})
        self.stage, self.stage2_epoch = state["stage"], state["stage2_epoch"]
        # Checkpoints from before the dynamics stage: stage 1 began at epoch 0.
        self.stage1_epoch = state.get("stage1_epoch", 0 if self.stage >= 1 else None)
        self.stage_starts = {int(k): v for k, v in state.get("starts", {}).items()}

    def on_train_epoch_start(self) -> None:
        # Mask R-CNN samples anchors and RoIs from the global RNG; seeding it from
        # (seed, epoch) makes a resumed run repeat an uninterrupted one exactly.
        torch.manual_seed(self.cfg.seed * 100003 + self.current_epoch)

    def on_train_epoch_end(self) -> None:
        # max_epochs counts stage 2's epochs; stage 1 is bounded by its own budget. With max_steps the steps are the
        # budget, and max_epochs never ends a run before them.
        if (self.cfg.max_steps <= 0 and self.stage2_epoch is not None
                and self.current_epoch + 1 - self.stage2_epoch >= self.cfg.max_epochs):
            self.trainer.should_stop = True

    # ---- steps ---------------------------------------------------------------------------

    def training_step(self, batch, batch_idx):
        context = self.cfg.clips.context
        if "frames" not in batch:  # the dynamics stage: the cache's objects, no frames
            terms = self.model.dynamics_losses(frame_objects(batch), context)
        elif "feats" in batch:  # stage 1: the cache's objects
            terms, _ = self.model.cached_losses(batch["frames"], frame_objects(batch), context)
        else:
            terms, _ = self.model.losses(batch["frames"], batch.get("targets"), batch.get("gt"), context)
        bad = [k for k, v in terms.items() if not torch.isfinite(v)]
        if bad:
            # Stop before the optimiser step: the last checkpoint stays the last good one.
            raise FloatingPointError(
                f"non-finite loss at step {self.global_step}: {', '.join(bad)} "
                f"({', '.join(f'{k}={float(terms[k]):.4g}' for k in bad)}); the last checkpoint is kept")
        bs = len(batch["video"])
        for k, v in terms.items():
            self.log(f"train/{k}", v, prog_bar=k in ("L", "L_pred"), batch_size=bs, sync_dist=False)
        self.log("train/stage", float(self.stage), batch_size=bs)
        return terms["L"]

    @property
    def _own(self) -> dict[str, bool]:
        """rollout()'s arguments for the model's own frames: validation judges model.fallback on them."""
        return {"fallback": False} if isinstance(self.model, OPA) else {}

    def on_validation_epoch_start(self) -> None:
        self._val = {"mse": [], "copy": []}
        self._val_pics = []

    def validation_step(self, batch, batch_idx):
        frames = batch["frames"]
        context = self.cfg.val_clips.context
        c0 = context - 1
        steps = frames.shape[1] - context
        truth = frames[:, context:]
        # In float32 as `opa evaluate` runs, whatever the training precision: val/mse picks best.ckpt.
        with torch.autocast(frames.device.type, enabled=False):
            if "feats" in batch:
                objects = frame_objects(batch)
                outs = self.model.cached_rollout(frames[:, c0], objects, steps, context, history=frames[:, :c0])
                # D's boxes against the cached targets, and holding them still: whether D's motion helps.
                dyn = self.model.dynamics_losses(objects, context, frames)
                for k in ("L_con_box", "L_con_box_static"):
                    self._val.setdefault(k, []).append(dyn[k].detach().reshape(1))
            elif c0 and getattr(self.model, "takes_history", False):
                outs = self.model.rollout(frames[:, c0], steps, batch.get("gt"), history=frames[:, :c0], **self._own)
            else:
                outs = self.model.rollout(frames[:, c0], steps, gt_since(batch.get("gt"), c0), **self._own)
            pred = torch.stack([o["I_hat"] for o in outs], 1).float()
        mse = mse_per_step(pred, truth)
        copy = mse_per_step(copy_last(frames[:, c0], steps), truth)
        self._val["mse"].append(mse.detach())
        self._val["copy"].append(copy.detach())
        need = self.cfg.log_images - len(self._val_pics)
        for b in range(min(need, frames.shape[0])):
            row_truth = [frames[b, t] for t in range(c0, frames.shape[1])]
            row_pred = [frames[b, c0]] + [pred[b, t] for t in range(steps)]
            self._val_pics.append(grid([[to_uint8(x) for x in row_truth], [to_uint8(x) for x in row_pred]]))

    def on_validation_epoch_end(self) -> None:
        if not self._val.get("mse"):
            return
        mse = self.all_gather(torch.cat(self._val["mse"])).reshape(-1, self._val["mse"][0].shape[1])
        copy = self.all_gather(torch.cat(self._val["copy"])).reshape(-1, self._val["copy"][0].shape[1])
        self.log("val/mse", mse.mean(), prog_bar=True, rank_zero_only=True)
        for k in ("L_con_box", "L_con_box_static"):
            if self._val.get(k):
                self.log(f"val/{k}", torch.cat(self._val[k]).mean(), rank_zero_only=True)
        self.log("val/mse_copy_last", copy.mean(), rank_zero_only=True)
        if isinstance(self.model, OPA) and self.model.cfg.fallback:
            before = self.model.fallback_steps()
            now = self.model.set_fallback(mse, copy)
            if now != before and self.trainer.is_global_zero:
                ratio = ", ".join(f"{r:.3f}" for r in (mse.mean(0) / copy.mean(0).clamp(min=1e-12)).tolist())
                self._say(f"model.fallback: step(s) {now or 'none'} copy the input frame from now on "
                          f"(validation MSE / copy-last per step {ratio} over {mse.shape[0]} clip(s)"
                          + ("; one clip shows too little to use the model at any step" if mse.shape[0] < 2 else "")
                          + ")")
        for k in range(mse.shape[1]):
            self.log(f"val/mse_step{k + 1}", mse[:, k].mean(), rank_zero_only=True)
            self.log(f"val/mse_copy_last_step{k + 1}", copy[:, k].mean(), rank_zero_only=True)
        if self._val_pics and self.trainer.is_global_zero:
            sheet = grid([[p] for p in self._val_pics])
            if self.image_dir is not None:
                write_image(self.image_dir / f"val_epoch{self.current_epoch:03d}.png", sheet)
            for logger in self.loggers:
                exp = getattr(logger, "experiment", None)
                if hasattr(exp, "add_image"):
                    exp.add_image("val/truth_over_prediction", sheet, self.global_step, dataformats="HWC")

    def configure_optimizers(self):
        oc = self.cfg.optim
        if not isinstance(self.model, OPA):
            # The pixel baselines: one group, no-factor's at D's learning rate, simvp's at its own.
            lr = self.cfg.simvp.lr if self.cfg.method == "simvp" else oc.lr_dynamics
            groups = [{"params": list(self.model.parameters()), "lr": lr, "name": self.cfg.method}]
        else:
            groups = [
                {"params": list(self.model.dynamics.parameters()), "lr": oc.lr_dynamics, "name": "dynamics"},
                {"params": list(self.model.generator.parameters()), "lr": oc.lr_generator, "name": "generator"},
            ]
            # In stage 1 (and with model.freeze_segmenter throughout) the segmenter gets no gradient, so Adam
            # leaves it alone; the group is always there, so a run resumes whatever freeze_segmenter says now.
            groups.append({"params": list(self.model.segmenter.parameters()), "lr": oc.lr_segmenter,
                           "name": "segmenter"})
        opt = torch.optim.Adam(groups)
        if oc.anneal <= 0:
            sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=oc.decay)
            return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "epoch"}}
        # Set after every step: the epoch's decay times how much of the budget is left.
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda _: oc.decay ** self.current_epoch * self._anneal())
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    def configure_gradient_clipping(self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None) -> None:
        if self.cfg.optim.grad_clip > 0:
            for group in optimizer.param_groups:
                torch.nn.utils.clip_grad_norm_(group["params"], self.cfg.optim.grad_clip)


def is_staged(cfg: TrainConfig) -> bool:
    """Whether the run has cached stages: the staged schedule, a model with a segmenter, and a share for them."""
    return cfg.schedule == "staged" and uses_segmenter(cfg) and cfg.staged.share > 0


def first_stage(cfg: TrainConfig) -> int:
    """0: the dynamics stage, 1: D and G on the cache, 2: joint training."""
    if not is_staged(cfg):
        return 2
    return 0 if cfg.staged.dynamics_share > 0 else 1


def cached_clips(cfg: TrainConfig) -> dict[str, list[ClipConfig]]:
    """The clips the cached stages read of each split: the cache holds their frames and no others."""
    train_clips = [cfg.clips]
    if cfg.staged.dynamics_share > 0:
        train_clips.append(replace(cfg.clips, horizon=cfg.staged.dynamics_horizon))
    return {"train": train_clips, "val": [cfg.val_clips]}


def cache_every(cfg: TrainConfig) -> int:
    """Stage 1's cached frame step: as set, or the largest that every training and validation clip lands on."""
    if cfg.staged.cache.every:
        return cfg.staged.cache.every
    clips = (cfg.clips, cfg.val_clips)
    return math.gcd(*[c.stride for c in clips], *[c.start for c in clips if c.starts == "fixed"]) or 1


def _saved_stage(last: Path) -> int:
    """The stage a training checkpoint was written in (2 for joint runs and checkpoints before stages)."""
    blob = read_torch_file(last, "an opa train checkpoint")
    return int(blob.get("opa_stage", {}).get("stage", 2))


def train(root: str | Path, out: str | Path, cfg: TrainConfig, segmenter: str | Path | None = None,
          resume: bool = False, log=print) -> dict[str, Any]:
    """Train ``cfg.method`` on ``root`` into ``out``; returns the final validation metrics and paths.

    ``resume`` continues from ``out/checkpoints/last.ckpt`` when there is one; without one
    the run starts afresh, by the same rules as a first run (the segmenter pre-trained, or
    resumed pre-training, into ``out/pretrain-seg`` when ``segmenter`` is not given).
    """
    root, out = Path(root), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    last = out / "checkpoints" / "last.ckpt"
    if last.is_file() and not resume:
        raise ValueError(f"{out}: holds a run already ({last}); pass --resume to continue it or choose a new --out")
    resuming = resume and last.is_file()
    if resume and not resuming:
        log(f"{out}: no checkpoint yet, starting from the beginning")
    cfg = with_machine_precision(cfg, log)
    labels: Path | None = label_file(root, "train")
    if uses_segmenter(cfg) and labels.is_file():
        cfg, said = resolve_camera(cfg, camera_moved_share(read_json(labels)))
        if said:
            log(said)
    config_lib.save(cfg, out / "config.yaml")
    if not uses_segmenter(cfg):
        labels = None  # the no-factor baselines have no segmenter to train
    elif not labels.is_file():
        raise FileNotFoundError(f"{labels}: no pseudo labels; run `opa pseudo-label {root}` first")
    else:
        warn_without_masks(labels, log)
    L.seed_everything(cfg.seed, workers=True, verbose=False)

    previous = read_json(out / "run.json") if resuming and (out / "run.json").is_file() else {}
    if segmenter is None and previous.get("segmenter"):
        segmenter = previous["segmenter"]
    if segmenter is None and uses_segmenter(cfg):
        seg_out = out / "pretrain-seg"
        if not (seg_out / "segmenter.pt").is_file():
            log(f"no --segmenter given: pre-training it first into {seg_out}")
            pretrain_segmenter(root, seg_out, replace(cfg.pretrain, segmenter=cfg.model.segmenter), log=log)
        segmenter = seg_out / "segmenter.pt"

    calibration = None
    if (cfg.method == "opa" and segmenter is not None and cfg.model.min_score_keep > 0
            and cfg.model.min_score > calibrate.FLOOR):
        score, calibration = calibrate.calibrate_min_score(root, segmenter, cfg.model.min_score,
                                                           cfg.model.min_score_keep, log)
        cfg = calibrate.with_min_score(cfg, score)
        config_lib.save(cfg, out / "config.yaml")  # the score the model uses, for evaluate and predict too

    module = OPAModule(cfg)
    module.image_dir = out / "images"
    module.log_fn = log
    if segmenter is not None and isinstance(module.model, OPA):
        # On a resume the checkpoint restores every weight; loading it anyway keeps the cache key of stage 1.
        segmenter = load_segmenter_weights(module.model, segmenter)  # a folder names its segmenter.pt
    # Where the run came from, for `opa evaluate` and `opa report` to find the data and figures.
    run_info = {**previous, "data": str(root.resolve()), "method": cfg.method, "schedule": cfg.schedule,
                "finished": False, "segmenter": str(Path(segmenter).resolve()) if segmenter is not None else None}
    if calibration is not None:
        run_info["min_score"] = calibration
    atomic_write_json(out / "run.json", run_info)

    with_gt = uses_ground_truth(cfg)
    # clips.starts: motion weighs each training clip by what the flow saw move in it (the pseudo labels), for every
    # method alike; the baselines read the file for that alone.
    label_path = label_file(root, "train")
    # staged.cache.window places each training video's cached window by the same motion.
    shares = (moving_share(read_json(label_path))
              if (cfg.clips.starts == "motion" or (cfg.schedule == "staged" and cfg.staged.cache.window))
              and label_path.is_file() else None)
    moving = shares if cfg.clips.starts == "motion" else None
    train_ds = ClipDataset(root, "train", cfg.clips, with_gt=with_gt, seed=cfg.seed, labels=labels, moving=moving)
    if len(train_ds) == 0:
        raise ValueError(f"{root}: no training clips (videos too short for {cfg.clips})")
    if with_gt and not any(rec.has_gt for rec in train_ds.store.videos("train")):
        raise ValueError(f"{root}: {cfg.method} needs ground truth, and the training videos have none")
    val_ds = ClipDataset(root, "val", cfg.val_clips, with_gt=with_gt)
    # The loader gets its own generator: drawing its workers' base seed from the
    # global RNG would shift Mask R-CNN's sampling differently after a resume.
    train_loader = DataLoader(train_ds, batch_size=cfg.batch_size, sampler=EpochSampler(train_ds, cfg.seed),
                              collate_fn=collate_clips, num_workers=cfg.num_workers, drop_last=False,
                              generator=torch.Generator().manual_seed(cfg.seed))
    val_loader = (DataLoader(val_ds, batch_size=cfg.batch_size, collate_fn=collate_clips,
                             num_workers=cfg.num_workers) if len(val_ds) else None)
    module.loaders[2] = (train_loader, val_loader)

    max_seconds = cfg.max_minutes * 60 if cfg.max_minutes else None
    # With max_steps the steps are the budget: the schedule (stages, anneal) and the cache follow the step count, so
    # a seed names one model on a machine kind; max_minutes is then only a safety net on training (said if it binds).
    by_steps = cfg.max_steps > 0
    if resuming and module.stage < 2 and _saved_stage(last) == 2:
        module.stage = 2  # past the cached stages already: the cache is neither built nor read
    if module.stage < 2:
        assert isinstance(module.model, OPA)
        bound = (cfg.staged.cache.max_share * max_seconds
                 if cfg.staged.cache.max_share is not None and max_seconds is not None and not by_steps else None)
        if cfg.staged.cache.window and shares is None:
            log(f"{label_path}: no pseudo labels, so staged.cache.window keeps each training video's first "
                f"{cfg.staged.cache.window} cached frames")
        cache = build_cache(module.model, root, out, replace(cfg.staged.cache, every=cache_every(cfg)), log=log,
                            max_seconds=bound, clips=cached_clips(cfg), moving=shares)
        index = read_json(cache / "index.json")
        cache_seconds = float(index["seconds"])
        run_info["cache"] = {"folder": str(cache), "seconds": cache_seconds, "complete": bool(index["complete"]),
                             "videos": index.get("videos_done", len(index["videos"])), "of": len(index["videos"])}
        atomic_write_json(out / "run.json", run_info)
        cached_train = CachedClips(cache, "train", cfg.clips, seed=cfg.seed, moving=moving)
        cached_val = CachedClips(cache, "val", cfg.val_clips)
        if len(cached_train) == 0:
            raise ValueError(f"{cache}: no cached training clips for {cfg.clips}")
        batch = cfg.staged.batch_size or cfg.batch_size
        module.loaders[1] = (
            DataLoader(cached_train, batch_size=batch, num_workers=cfg.num_workers,
                       sampler=EpochSampler(cached_train, cfg.seed, cfg.staged.epoch_steps * batch),
                       generator=torch.Generator().manual_seed(cfg.seed)),
            DataLoader(cached_val, batch_size=batch, num_workers=cfg.num_workers) if len(cached_val) else None)
        if cfg.staged.dynamics_share > 0:
            # Only the objects: D's stage renders no frame, so none is read; nor features D neither reads nor changes.
            dyn = CachedClips(cache, "train", replace(cfg.clips, horizon=cfg.staged.dynamics_horizon),
                              seed=cfg.seed, frames=False, features=cfg.model.dynamics.reads_features,
                              moving=moving)
            if len(dyn) == 0:
                raise ValueError(f"{cache}: no cached training clips of horizon {cfg.staged.dynamics_horizon} "
                                 f"for the dynamics stage; lower staged.dynamics_horizon")
            dbatch = cfg.staged.dynamics_batch_size
            module.loaders[0] = (
                DataLoader(dyn, batch_size=dbatch, num_workers=cfg.num_workers,
                           sampler=EpochSampler(dyn, cfg.seed, cfg.staged.epoch_steps * dbatch),
                           generator=torch.Generator().manual_seed(cfg.seed)),
                module.loaders[1][1])
        if max_seconds is not None and not by_steps:
            # The cache was built in the cached stages' time: the budget is wall time, all of it.
            train_seconds = max_seconds - cache_seconds
            module.stage_ends = {0: cfg.staged.dynamics_share * train_seconds,
                                 1: cfg.staged.share * max_seconds - cache_seconds}
            max_seconds = train_seconds

    module.train_seconds = None if by_steps else max_seconds
    # last.ckpt after every epoch (monitoring the step count, which always grows), and
    # best.ckpt by val MSE when there is a val split.
    callbacks: list[L.Callback] = [L.pytorch.callbacks.ModelCheckpoint(
        dirpath=out / "checkpoints", filename="last", monitor="step", mode="max", save_top_k=1,
        every_n_epochs=1, auto_insert_metric_name=False, enable_version_counter=False)]
    if val_loader is not None:
        callbacks.append(L.pytorch.callbacks.ModelCheckpoint(
            dirpath=out / "checkpoints", filename="best", monitor="val/mse", mode="min", save_top_k=1,
            every_n_epochs=1, auto_insert_metric_name=False, enable_version_counter=False))
    if cfg.optim.ema > 0:
        callbacks.append(WeightEMA(cfg.optim.ema))
    # A new log version per (resumed) session: Lightning clears a version it reopens.
    loggers = [L.pytorch.loggers.CSVLogger(out, name="logs")]
    try:
        loggers.append(L.pytorch.loggers.TensorBoardLogger(out, name="tensorboard"))
    except ModuleNotFoundError:
        log("tensorboard is not installed: logging to CSV only")
    staged = module.stage < 2 or (resuming and is_staged(cfg))
    # Lightning's accelerator lines, tips and internal warnings go to OUT/logs/lightning.log, not the terminal.
    with lightning_log(out / "logs" / "lightning.log"):
        trainer = L.Trainer(
            # Stage 2 counts its own epochs (on_train_epoch_end); stage 1 is bounded by its budget.
            # With max_steps the steps are the budget: max_epochs must not end a run before them.
            max_epochs=-1 if staged or by_steps else cfg.max_epochs, max_steps=cfg.max_steps,
            max_time={"seconds": max(max_seconds, 1.0)} if max_seconds is not None else None,
            accelerator=cfg.accelerator, devices=cfg.devices, strategy=cfg.strategy, precision=cfg.precision,
            callbacks=callbacks, logger=loggers, log_every_n_steps=1 if len(train_loader) < 10 else 10,
            num_sanity_val_steps=0, reload_dataloaders_every_n_epochs=1,
            enable_model_summary=False, default_root_dir=out, use_distributed_sampler=cfg.devices > 1,
            plugins=[AtomicCheckpointIO()],  # a kill mid-write never leaves a half-written checkpoint
        )
        if resuming:
            log(f"{last}: resuming")
        trainer.fit(module, ckpt_path=str(last) if resuming else None)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}
    best = next((c for c in callbacks if getattr(c, "monitor", None) == "val/mse"), None)
    if best is not None and best.best_model_score is not None:
        metrics["best_val/mse"] = float(best.best_model_score)
    steps = int(trainer.global_step)
    cut_short = by_steps and steps < cfg.max_steps
    if cut_short and trainer.is_global_zero:
        if cfg.max_minutes is not None:
            log(f"{out}: max_minutes {cfg.max_minutes:g} stopped training at step {steps} of max_steps "
                f"{cfg.max_steps}; this machine is slower than the preset assumed (raise max_minutes to train every step)")
        else:
            log(f"{out}: training stopped at step {steps} of max_steps {cfg.max_steps}")
    if trainer.is_global_zero:
        atomic_write_json(out / "run.json", {**run_info, "finished": True, "metrics": metrics,
                                             **({"cut_short": {"step": steps, "of": cfg.max_steps}}
                                                if cut_short else {}),
                                             "steps": steps, "stage": module.stage,
                                             "stage2_epoch": module.stage2_epoch,
                                             "budget": module.budget(int(trainer.global_step))})
        log(f"{out}: {int(trainer.global_step)} steps; " + ", ".join(
            f"{k} {v['steps']} steps in {v['seconds']:.0f} s" for k, v in module.budget(int(trainer.global_step)).items())
            + (f"; caching {run_info['cache']['seconds']:.0f} s" if "cache" in run_info else ""))
    return {"metrics": metrics, "checkpoint": str(last), "out": str(out)}


