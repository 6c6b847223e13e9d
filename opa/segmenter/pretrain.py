"""``opa pretrain-seg``: train the instance segmenter on the pseudo labels.

The paper pre-trains Mask R-CNN on the pseudo ground truth of a small set of
training sequences before joint training (section "Instance Segmentation";
L_seg = L_cls + L_box + L_mask + L_obj + L_reg). Lightning runs the loop:
checkpoints, resume, progress bar, CSV logs. Afterwards the segmenter is
scored against the simulator's ground truth with COCO AP over all objects,
static ones included, before and after training.

Beyond the paper, ``rounds`` > 1 self-trains (opa.segmenter.self_train): each
further round fine-tunes on the motion masks plus the last round's confident
detections of objects motion never showed, and eval.json's ``rounds`` shows
what each round gave.
"""
from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from opa import config as config_lib
from opa.data.augment import Augmented
from opa.data.coco import CocoInstances, collate_instances, ground_truth_coco, load_image
from opa.data.store import Store
from opa.segmenter.ap import (binary_masks, evaluate_detector, format_ap, format_motion_recall, mean_ap,
                              motion_recall)
from opa.io import atomic_torch_save, atomic_write_bytes, atomic_write_json, read_image, read_json, read_torch_file, write_image
from opa.segmenter.config import PretrainSegConfig
from opa.runtime import with_machine_precision
from opa.segmenter.model import Segmenter, build_segmenter
from opa.engine import AtomicCheckpointIO, lightning_log
from opa.segmenter.self_train import evenly_spaced
from opa.viz import grid, overlay, write_index


def training_seconds(trainer: L.Trainer) -> float | None:
    """Seconds of training so far by the trainer's Timer (Lightning adds one for ``max_time`` and restores it
    on resume); None when it has none. Both trainings' time-budgeted schedules read it."""
    timer = next((c for c in trainer.callbacks if isinstance(c, L.pytorch.callbacks.Timer)), None)
    return timer.time_elapsed("train") if timer is not None else None


class SegmenterModule(L.LightningModule):
    """L_seg on pseudo-labelled frames; validation is the same loss on the val split."""

    def __init__(self, cfg: PretrainSegConfig):
        super().__init__()
        self.cfg = cfg
        self.save_hyperparameters({"config": config_lib.to_dict(cfg)})
        self.segmenter: Segmenter = build_segmenter(cfg.segmenter)

    def training_step(self, batch, batch_idx):
        images, targets = batch
        losses = self.segmenter.losses(images, targets)
        for k, v in losses.items():
            self.log(f"train/{k}", v, prog_bar=k == "L_seg", batch_size=len(targets))
        if not torch.isfinite(losses["L_seg"]):
            bad = [k for k, v in losses.items() if not torch.isfinite(v)]
            raise FloatingPointError(f"non-finite segmenter loss at step {self.global_step}: {', '.join(bad)}")
        return losses["L_seg"]

    def on_train_start(self) -> None:
        # Lightning keeps the modes it finds at fit; whatever ran before (scoring, loading) the segmenter trains in
        # train mode, BatchNorm normalising each batch by its own statistics and learning the running ones from it.
        self.segmenter.train()

    def validation_step(self, batch, batch_idx):
        images, targets = batch
        # In Lightning's eval mode, so BatchNorm normalises with its running statistics and learns none from the
        # val frames; in a forked random state, so the samplers' draws leave the training's own untouched. Watching
        # (val_every) then never changes the segmenter a seed names.
        with torch.random.fork_rng(devices=[]):
            losses = self.segmenter.losses(images, targets)
        self.log("val/L_seg", losses["L_seg"], prog_bar=True, batch_size=len(targets), sync_dist=True)

    def _budget_spent(self) -> float:
        """The share of the round's max_minutes spent (Lightning's Timer, which a resumed round restores), for
        ``schedule: budget``; 0 with ``schedule: steps``, no time bound, or no trainer yet."""
        if self.cfg.schedule != "budget" or not self.cfg.max_minutes or self._trainer is None:
            return 0.0
        elapsed = training_seconds(self.trainer)
        return 0.0 if elapsed is None else elapsed / (self.cfg.max_minutes * 60)

    def configure_optimizers(self):
        params = [p for p in self.segmenter.parameters() if p.requires_grad]
        if self.cfg.optimizer == "sgd":
            opt = torch.optim.SGD(params, lr=self.cfg.lr, momentum=0.9, weight_decay=self.cfg.weight_decay)
        else:
            opt = torch.optim.AdamW(params, lr=self.cfg.lr, weight_decay=self.cfg.weight_decay)
        warm, total = max(1, self.cfg.warmup_steps), max(1, self.cfg.steps)

        def factor(step: int) -> float:
            if step < warm:
                return (step + 1) / warm
            done = min(1.0, max((step - warm) / max(1, total - warm), self._budget_spent()))
            return self.cfg.lr_end + (1 - self.cfg.lr_end) * 0.5 * (1 + math.cos(math.pi * done))

        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


class APCurve(L.Callback):
    """Mask AP50 (all, static, moving objects) every ``every`` steps on a few eval frames, into ``path``.

    The curve spans resumed runs: points already in the file are kept, and
    ``seconds`` counts training time since the round's first run began
    (scoring time excluded).
    """

    def __init__(self, path: Path, root: Path, gt: dict[str, Any], every: int, frames: int, size: int,
                 precision: str, other: tuple[Path, dict[str, Any]] | None = None):
        self.path, self.root, self.every, self.size, self.precision = path, root, every, size, precision
        self.gt = _spaced(gt, frames)
        # ``other``: (root, ground truth) of a look training never sees, scored alike as "other".
        self.other = (other[0], _spaced(other[1], frames)) if other is not None else None
        self.points: list[dict[str, Any]] = read_json(path)["points"] if path.is_file() else []
        self.spent = self.points[-1]["seconds"] if self.points else 0.0
        self.t0 = time.perf_counter()

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if step % self.every or any(p["step"] == step for p in self.points):
            return
        seconds = self.spent + time.perf_counter() - self.t0
        t1 = time.perf_counter()
        ev = evaluate_detector(detect_fn(module.segmenter, self.precision), self.root, self.gt, self.size,
                               progress=False)
        point = {"step": step, "seconds": round(seconds, 1),
                 **{k: ev[k]["mask"]["AP50"] for k in ("all", "static", "moving")}}
        if self.other is not None:
            point["other"] = evaluate_detector(detect_fn(module.segmenter, self.precision), self.other[0],
                                               self.other[1], self.size, progress=False)["all"]["mask"]["AP50"]
        self.points.append(point)
        atomic_write_json(self.path, {"frames": len(self.gt["images"]), "metric": "mask AP50", "points": self.points,
                                      **({"other": str(self.other[0])} if self.other is not None else {})})
        self.t0 += time.perf_counter() - t1  # scoring is not training time


def _spaced(gt: dict[str, Any], frames: int) -> dict[str, Any]:
    step = max(1, len(gt["images"]) // frames)  # as since the curve existed: a resumed curve's frames
    return gt_subset(gt, gt["images"][::step][:frames])


def gt_subset(gt: dict[str, Any], images: list[dict[str, Any]]) -> dict[str, Any]:
    """A ground-truth COCO dict cut down to ``images`` (some of its own) and their annotations."""
    ids = {im["id"] for im in images}
    return {**gt, "images": images, "annotations": [a for a in gt["annotations"] if a["image_id"] in ids]}


def _train_videos(root: Path, n: int | None) -> list[str] | None:
    if n is None:
        return None
    names = [r.name for r in Store(root).videos("train")]
    return names[:n]


def label_file(root: Path, split: str) -> Path:
    return Path(root) / "labels" / f"pseudo_{split}.json"


def warn_without_masks(labels: Path, log=print) -> None:
    """One line when a pseudo-label file holds no mask at all: a segmenter trained on it learns no objects."""
    coco = read_json(labels)
    if not coco.get("annotations"):
        log(f"warning: {labels}: no pseudo masks in its {len(coco.get('images', []))} frames, so the segmenter "
            f"learns no objects; lower the motion threshold (opa pseudo-label --threshold) or check that objects move")


def _draw_detections(root: Path, images: list[dict[str, Any]], size: int, dets) -> list[np.ndarray]:
    out = []
    for im, det in zip(images, dets):
        frame = (load_image(root, im["file_name"], size).permute(1, 2, 0).numpy() * 255).astype(np.uint8)
        boxes = det.boxes.detach().float().cpu()
        out.append(overlay(frame, list(binary_masks(det, boxes, size, size)), boxes.tolist(),
                           scale=max(1, 224 // size)))
    return out


def _viz_images(gt: dict[str, Any], n: int, seed: int) -> list[dict[str, Any]]:
    if n <= 0 or not gt["images"]:
        return []
    rng = np.random.default_rng(seed)
    idx = sorted(rng.choice(len(gt["images"]), size=min(n, len(gt["images"])), replace=False))
    return [gt["images"][i] for i in idx]


def detect_fn(segmenter: Segmenter, precision: str = "32-true",
              thresholds: tuple[float, ...] | None = (0.05, 0.0)):
    """detect() for COCO AP: scores down to 0.05 as COCO evaluations customarily keep.

    OPA itself uses the authors' fallback (0.7 first), which would leave AP only
    the confident detections and understate it; ``thresholds=None`` keeps that
    fallback (the detections OPA's entities come from). With a ``bf16`` precision the
    detector runs under bfloat16 autocast, as it trained (2.5 x faster on a
    CPU with bf16 units: bench/segmenter.py --data).
    """
    def detect(images: torch.Tensor):
        # Eval mode while detecting, then the mode it found: a training that scores along the way (the AP curve, the
        # "before" scores) must go on training BatchNorm, not normalise with statistics it no longer learns.
        was_training = segmenter.training
        segmenter.eval()
        operating = segmenter.cfg
        if thresholds is not None:
            segmenter.cfg = replace(operating, score_thresholds=thresholds)
        device = next(segmenter.parameters()).device
        try:
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision.startswith("bf16")):
                return segmenter.detect(images.to(device))
        finally:
            segmenter.cfg = operating
            segmenter.train(was_training)

    return detect


class NoTrainingImages(ValueError):
    """A round's labels hold no frame to train on (no motion mask, no self-label)."""


def _train_round(root: Path, out: Path, cfg: PretrainSegConfig, labels: Path, init: Path | None,
                 log=print) -> dict[str, Any]:
    """One round: train on ``labels`` (from ``init``'s weights, else from cfg.segmenter.init), write checkpoints,
    ``segmenter.pt``, AP before/after and figures into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    L.seed_everything(cfg.seed, workers=True, verbose=False)

    size = cfg.segmenter.image_size
    videos = _train_videos(root, cfg.train_videos)
    train: Dataset = CocoInstances(root, labels, size, videos=videos, skip_empty=cfg.skip_empty)
    if cfg.augment.active:
        train = Augmented(train, cfg.augment)
    val_path = label_file(root, "val")
    val = CocoInstances(root, val_path, size) if val_path.is_file() else None
    if len(train) == 0:
        raise NoTrainingImages(f"{labels}: no training images")
    gen = torch.Generator().manual_seed(cfg.seed)
    train_loader = DataLoader(train, batch_size=cfg.batch_size, shuffle=True, drop_last=len(train) > cfg.batch_size,
                              collate_fn=collate_instances, num_workers=cfg.num_workers, generator=gen)
    # Its own generator: each validation makes an iterator, which draws a seed from the global RNG otherwise.
    val_loader = (DataLoader(val, batch_size=cfg.batch_size, collate_fn=collate_instances, num_workers=cfg.num_workers,
                             generator=torch.Generator().manual_seed(cfg.seed)) if val is not None and len(val) else None)

    module = SegmenterModule(cfg)
    if init is not None:
        _load_weights(module.segmenter, init)
    has_gt = any(r.has_gt for r in Store(root).videos(cfg.eval_split))
    gt = ground_truth_coco(root, cfg.eval_split, every=cfg.eval_every) if has_gt else None
    if gt is not None and cfg.eval_frames:
        gt = gt_subset(gt, evenly_spaced(gt["images"], cfg.eval_frames))
    viz_images = _viz_images(gt, cfg.viz, cfg.seed) if gt else []
    ckpt_dir = out / "checkpoints"
    last = ckpt_dir / "last.ckpt"
    report: dict[str, Any] = {"train_images": len(train), "val_images": len(val) if val else 0}
    resuming = last.is_file()
    before_path = out / "eval_before.json"
    if gt is not None:
        # Scored once and kept for a resume; again if it was scored on other frames (eval_frames changed since).
        before = read_json(before_path) if before_path.is_file() else None
        if before is None or before.get("images") != len(gt["images"]):
            log(f"scoring the untrained segmenter on {len(gt['images'])} {cfg.eval_split} frames")
            before = evaluate_detector(detect_fn(module.segmenter, cfg.precision), root, gt, size)
            atomic_write_json(before_path, before)
        report["before"] = before
    # Drawn now and kept on disk, so a resumed run still shows the untrained model.
    before_files = [out / "viz" / f"before_{k:02d}.png" for k in range(len(viz_images))]
    if viz_images and not all(p.is_file() for p in before_files):
        with torch.no_grad():
            imgs = torch.stack([load_image(root, im["file_name"], size) for im in viz_images])
            for p, pic in zip(before_files, _draw_detections(root, viz_images, size, detect_fn(module.segmenter, cfg.precision)(imgs))):
                write_image(p, pic)

    checkpoint = L.pytorch.callbacks.ModelCheckpoint(
        dirpath=ckpt_dir, filename="step{step}", save_last=True, every_n_train_steps=cfg.val_every,
        save_top_k=1 if val_loader is not None else 0,
        monitor="val/L_seg" if val_loader is not None else None, mode="min", auto_insert_metric_name=False,
    )
    callbacks: list[L.Callback] = [checkpoint]
    if cfg.curve_every and gt is not None:
        other = None
        if cfg.curve_data:
            other_gt = ground_truth_coco(cfg.curve_data, cfg.eval_split, every=cfg.eval_every)
            if not other_gt["images"]:
                raise ValueError(f"curve_data {cfg.curve_data}: no {cfg.eval_split} frames with ground truth")
            other = (Path(cfg.curve_data), other_gt)
        callbacks.append(APCurve(out / "ap_curve.json", root, gt, cfg.curve_every, cfg.curve_frames, size,
                                 cfg.precision, other))
    # Lightning's accelerator lines, tips and internal warnings go to OUT/logs/lightning.log, not the terminal.
    with lightning_log(out / "logs" / "lightning.log"):
        trainer = L.Trainer(
            max_steps=cfg.steps, max_time={"seconds": cfg.max_minutes * 60} if cfg.max_minutes else None,
            accelerator=cfg.accelerator, devices=cfg.devices, precision=cfg.precision,
            callbacks=callbacks, logger=L.pytorch.loggers.CSVLogger(out, name="logs"),  # a new version per run (resuming adds one)
            val_check_interval=min(cfg.val_every, len(train_loader)) if val_loader is not None else None,
            check_val_every_n_epoch=None if val_loader is not None else 1,
            limit_val_batches=25, log_every_n_steps=min(10, cfg.steps), enable_model_summary=False,
            num_sanity_val_steps=0, default_root_dir=out, gradient_clip_val=cfg.grad_clip or None,
            plugins=[AtomicCheckpointIO()],  # a kill mid-write never leaves a half-written checkpoint
        )
        if resuming:
            log(f"{last}: resuming from step {torch.load(last, map_location='cpu', weights_only=False)['global_step']}")
        trainer.fit(module, train_loader, val_loader, ckpt_path=str(last) if resuming else None)
    report["steps"] = trainer.global_step
    seconds = training_seconds(trainer)  # fit()'s time: the AP scorings before and after are not in it (bench --run)
    if seconds is not None:
        report["train_seconds"] = round(seconds, 1)
    if cfg.max_minutes and trainer.global_step < cfg.steps:
        # The steps are the budget; the time bound is a safety net for a slower machine, and says when it caught one.
        report["cut_short"] = {"by": "max_minutes", "minutes": cfg.max_minutes, "step": trainer.global_step,
                               "of": cfg.steps}
        log(f"{out}: its {cfg.max_minutes:.1f} min were spent at step {trainer.global_step} of {cfg.steps}, so this "
            f"segmenter is not the one its steps would give on a faster machine")

    seg = module.segmenter
    atomic_torch_save({"config": config_lib.to_dict(cfg.segmenter), "state_dict": seg.state_dict()},
                      out / "segmenter.pt")
    if gt is not None:
        report["after"] = evaluate_detector(detect_fn(seg, cfg.precision), root, gt, size)
    if val is not None and any(val.anns.values()):
        # No annotation needed: how many of what the flow saw move in the val videos the segmenter finds, by score.
        # The val dataset holds the file's frames and masks already.
        scored = evenly_spaced([im for im in val.images if val.anns[im["id"]]], cfg.eval_frames or None)
        motion = {"images": scored, "annotations": [a for im in scored for a in val.anns[im["id"]]]}
        report["motion_recall"] = motion_recall(
            detect_fn(seg, cfg.precision, thresholds=None), root, motion, size)  # as OPA detects: as min_score_keep
    if gt is not None or "motion_recall" in report:
        atomic_write_json(out / "eval.json", {"split": cfg.eval_split, "every": cfg.eval_every, **report})
    if gt is not None:
        log(format_ap(report["before"], f"before training ({cfg.eval_split}, {report['before']['images']} frames)"))
        log(format_ap(report["after"], f"after training ({cfg.eval_split})"))
    else:
        log(f"{root}: no ground truth in the {cfg.eval_split} split, so no AP is computed")
    if "motion_recall" in report:
        log(f"{val_path}: {format_motion_recall(report['motion_recall'])}")
    if viz_images:
        with torch.no_grad():
            imgs = torch.stack([load_image(root, im["file_name"], size) for im in viz_images])
            after_pics = _draw_detections(root, viz_images, size, detect_fn(seg, cfg.precision)(imgs))
        items = []
        for k, (im, after) in enumerate(zip(viz_images, after_pics)):
            write_image(out / "viz" / f"detections_{k:02d}.png", grid([[read_image(before_files[k]), after]]))
            items.append((f"{im['video']} frame {im['frame']}: before | after training", f"detections_{k:02d}.png"))
        write_index(out / "viz" / "index.html", "Detections before and after segmenter training", items)
    report["mask_AP50"] = mean_ap(report["after"]) if "after" in report else None
    return report


def _load_weights(segmenter: Segmenter, path: Path) -> Segmenter:
    """A round's ``segmenter.pt`` weights into ``segmenter`` (the next round starts from them)."""
    segmenter.load_state_dict(read_torch_file(path, "a segmenter (opa pretrain-seg's segmenter.pt)")["state_dict"])
    return segmenter


def _round_entry(r: int, report: dict[str, Any], labels: Path, steps: int, seconds: float,
                 self_training: dict[str, Any] | None) -> dict[str, Any]:
    """What eval.json's ``rounds`` holds per round: AP over all, static and moving objects after it."""
    entry: dict[str, Any] = {"round": r, "labels": str(labels), "steps": steps, "seconds": round(seconds, 1),
                             "train_images": report["train_images"], "mask_AP50": report.get("mask_AP50")}
    if "after" in report:
        entry["after"] = report["after"]
    if "motion_recall" in report:
        entry["motion_recall"] = report["motion_recall"]
    for key in ("train_seconds", "cut_short"):
        if key in report:
            entry[key] = report[key]
    if self_training is not None:
        entry["self_training"] = self_training
    return entry


def pretrain_segmenter(root: str | Path, out: str | Path, cfg: PretrainSegConfig, log=print) -> dict[str, Any]:
    """Train the segmenter on ``root``'s pseudo labels, in ``cfg.rounds`` rounds; returns the last round's report.

    One round (the paper) trains in ``out`` itself. With more, round r trains
    in ``out/round<r>``; after it, its segmenter labels the training frames
    (opa.segmenter.self_train) and round r+1 fine-tunes its weights on those
    labels. ``out/segmenter.pt`` is the last round's; ``out/eval.json`` holds
    AP before training, after the last round, and per round under ``rounds``,
    and the share of the val split's motion masks found by score
    (``motion_recall``: no ground truth needed).
    Every round resumes where it stopped; finished rounds are not rerun.
    """
    from opa.segmenter.self_train import write_self_labels

    root, out = Path(root), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = with_machine_precision(cfg, log)
    config_lib.save(cfg, out / "config.yaml")
    base = label_file(root, "train")
    if cfg.rounds == 1:
        t0 = time.perf_counter()
        report = _train_round(root, out, cfg, base, None, log)
        report["rounds"] = [_round_entry(1, report, base, report["steps"], time.perf_counter() - t0, None)]
        if (out / "eval.json").is_file():
            atomic_write_json(out / "eval.json", {**read_json(out / "eval.json"), "rounds": report["rounds"]})
        return report

    rounds: list[dict[str, Any]] = []
    labels, init, info, report = base, None, None, {}
    skipped: list[dict[str, Any]] = []
    round_steps = [cfg.steps] + [cfg.self_train.steps or cfg.steps] * (cfg.rounds - 1)
    for r in range(1, cfg.rounds + 1):
        rdir = out / f"round{r}"
        steps = round_steps[r - 1]
        minutes = cfg.max_minutes * steps / sum(round_steps) if cfg.max_minutes else None
        done = rdir / "round.json"
        if done.is_file():
            entry = read_json(done)
            if not entry.get("skipped"):
                log(f"{rdir}: round {r} already trained (mask AP50 {entry.get('mask_AP50')})")
        else:
            log(f"round {r} of {cfg.rounds}: training on {labels}")
            if r > 1 and "after" in rounds[-1] and not (rdir / "eval_before.json").is_file():
                rdir.mkdir(parents=True, exist_ok=True)  # the last round's result: not scored twice
                atomic_write_json(rdir / "eval_before.json", rounds[-1]["after"])
            t0 = time.perf_counter()
            try:
                report = _train_round(root, rdir, replace(cfg, steps=steps, max_minutes=minutes), labels, init, log)
                entry = _round_entry(r, report, labels, report["steps"], time.perf_counter() - t0, info)
            except NoTrainingImages:
                if r == 1:
                    raise
                # A self-training round that found nothing to learn: the segmenter it would fine-tune is the result.
                entry = {"round": r, "labels": str(labels), "steps": 0, "skipped": "no training images",
                         "self_labels": info}
            atomic_write_json(done, entry)
        if entry.get("skipped"):
            skipped.append(entry)
            log(f"round {r} of {cfg.rounds} skipped: {labels} holds no training images (the last round's segmenter "
                f"found nothing to add), so round {r - 1}'s segmenter is the result")
            break
        rounds.append(entry)
        init = rdir / "segmenter.pt"
        if r < cfg.rounds:
            # Self-labels are found at the size the next round trains at, not at detect_size: labels found on the
            # larger copy scored lower after round 2 (docs/results.md, "Detecting on a larger copy of the frame").
            seg = _load_weights(build_segmenter(replace(cfg.segmenter, detect_size=None)), init)
            labels = out / f"round{r + 1}" / "labels_train.json"
            frames = cfg.self_train.frames
            read = round_steps[r] * cfg.batch_size * cfg.devices  # frames the next round's steps read
            limit = read if frames == "steps" else None if frames == "all" else frames
            info = write_self_labels(labels, root, base, detect_fn(seg, cfg.precision), cfg.segmenter.image_size,
                                     cfg.self_train, r, log, limit=limit, videos=_train_videos(root, cfg.train_videos))
    atomic_write_bytes(out / "segmenter.pt", init.read_bytes())
    first = read_json(out / "round1" / "eval_before.json") if (out / "round1" / "eval_before.json").is_file() else None
    last_recall = {"motion_recall": rounds[-1]["motion_recall"]} if "motion_recall" in rounds[-1] else {}
    if "after" in rounds[-1] or last_recall:
        scores = {"before": first, "after": rounds[-1]["after"]} if "after" in rounds[-1] else {}
        atomic_write_json(out / "eval.json", {"split": cfg.eval_split, "every": cfg.eval_every, **scores,
                                              **last_recall, "rounds": rounds,
                                              **({"skipped_rounds": skipped} if skipped else {})})
    for e in rounds:
        if "after" in e:
            log(format_ap(e["after"], f"after round {e['round']} ({cfg.eval_split})"))
    return {**report, "rounds": rounds, "mask_AP50": rounds[-1].get("mask_AP50"), "before": first,
            "after": rounds[-1].get("after"), **last_recall}
