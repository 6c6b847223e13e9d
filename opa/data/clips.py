"""Clips of a dataset for the learning stages: context frames + horizon frames.

The paper's protocol (the authors' evaluation): frames rendered at 224 px are resized
bilinearly to 112 px, values in [0, 1]; one clip per video starting at frame
4 with stride 2, one context frame and three predicted frames (4, 6, 8, 10).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Mapping

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from opa.config import option
from opa.data import store
from opa.data.coco import CocoInstances, empty_target


@dataclass
class ClipConfig:
    start: int = option(4, "first context frame of a clip (fixed starts)")
    stride: int = option(2, "frames between consecutive clip frames")
    context: int = option(1, "input frames")
    horizon: int = option(3, "predicted frames")
    size: int = option(112, "model resolution in pixels (square)")
    starts: Literal["fixed", "random", "motion", "all"] = option(
        "fixed", "fixed: one clip per video at `start`; random: one per video at a random start; motion: one per "
        "video (every video is still drawn once an epoch), its start drawn in proportion to how much moves in the "
        "clip's frames (the share of each frame the pseudo labels' flow masks cover, averaged over the clip, plus "
        "motion_floor times its mean over all clips, so still stretches are drawn too, less often; training clips "
        "only); all: every start")
    motion_floor: float = option(
        0.25, "starts: motion: the weight every start has beside its motion, as a multiple of the mean motion (0: "
        "a start where nothing moves is never drawn, unless nothing in its video moves: then all are alike)")

    def __post_init__(self) -> None:
        if (self.start < 0 or self.stride < 1 or self.context < 1 or self.horizon < 0 or self.size < 8
                or self.motion_floor < 0):
            raise ValueError(f"invalid clip settings: {self}")

    @property
    def length(self) -> int:
        return self.context + self.horizon

    @property
    def span(self) -> int:
        """Frames of the video a clip covers, first to last inclusive."""
        return (self.length - 1) * self.stride + 1


def clip_indices(start: int, cfg: ClipConfig) -> list[int]:
    """Video frame indices of the clip that starts at ``start``."""
    return [start + k * cfg.stride for k in range(cfg.length)]


def valid_starts(num_frames: int, cfg: ClipConfig) -> list[int]:
    """Starts whose whole clip lies inside a video of ``num_frames`` frames."""
    if cfg.starts == "fixed":
        return [cfg.start] if cfg.start + cfg.span <= num_frames else []
    return list(range(0, num_frames - cfg.span + 1))


def draw_start(starts: list[int], seed: int, epoch: int, index: int, weights: np.ndarray | None = None) -> int:
    """Clip ``index``'s start in ``epoch``: seeded by (seed, epoch, index), so runs and resumed runs repeat;
    with ``weights`` (one per start, summing to 1) drawn in proportion to them."""
    if len(starts) == 1:
        return starts[0]
    rng = np.random.default_rng([seed, epoch, index])
    if weights is not None:
        return int(starts[rng.choice(len(starts), p=weights)])
    return int(starts[rng.integers(len(starts))])


def motion_weights(items: list[tuple[str, list[int]]], cfg: ClipConfig,
                   moving: Mapping[str, Mapping[int, float]] | None, where: str) -> list[np.ndarray | None]:
    """``starts: motion``: per item (video, its starts) the probabilities of its starts, each start's motion
    (the mean moving share of the clip's frames that have labels; see :func:`opa.data.coco.moving_share`)
    plus ``motion_floor`` times the mean over every item's starts. None (uniform) per item for other start
    rules, where nothing moves anywhere, or, with no floor, in a video where nothing moves."""
    if cfg.starts != "motion":
        return [None] * len(items)
    if moving is None:
        raise ValueError(f"{where}: starts=motion draws clips by what the flow saw move in them, which only the "
                         f"training clips are told (clips.starts, from the pseudo labels: run `opa pseudo-label` "
                         f"first); validation and evaluation clips take fixed, random or all")
    raw = []
    for video, starts in items:
        frames = moving.get(video, {})
        raw.append(np.array([np.mean([frames[f] for f in clip_indices(s, cfg) if f in frames] or [0.0])
                             for s in starts]))
    mean = float(np.concatenate(raw).mean()) if raw else 0.0
    if mean <= 0:
        return [None] * len(items)
    weights = [r + cfg.motion_floor * mean for r in raw]
    return [w / w.sum() if w.sum() > 0 else None for w in weights]


def resize_frame(frame: np.ndarray, size: int) -> np.ndarray:
    if frame.shape[:2] == (size, size):
        return frame
    return cv2.resize(frame, (size, size), interpolation=cv2.INTER_LINEAR)


def gt_at_frames(gt: dict[str, Any], indices: list[int], height: int, width: int, size: int) -> dict[str, torch.Tensor]:
    """Ground truth of the clip's frames at model resolution, (T, O, ...) per field."""
    sx, sy = size / width, size / height
    scale = np.array([sx, sy, sx, sy], dtype=np.float32)
    n_obj = len(gt["objects"])
    t = len(indices)
    boxes = np.zeros((t, n_obj, 4), np.float32)
    centers = np.zeros((t, n_obj, 2), np.float32)
    visible = np.zeros((t, n_obj), bool)
    masks = np.zeros((t, n_obj, size, size), bool)
    has_masks = True
    for ti, fi in enumerate(indices):
        for k, obj in enumerate(gt["frames"][fi]):
            visible[ti, k] = bool(obj["visible"])
            centers[ti, k] = np.asarray(obj["center"], np.float32) * scale[:2]
            if obj["box"] is not None:
                boxes[ti, k] = np.asarray(obj["box"], np.float32) * scale
            if obj.get("mask") is None:
                has_masks = False
            elif obj["visible"]:
                m = store.decode_mask(obj["mask"]).astype(np.float32)
                masks[ti, k] = cv2.resize(m, (size, size), interpolation=cv2.INTER_AREA) >= 0.5
    out = {
        "boxes": torch.from_numpy(boxes),
        "centers": torch.from_numpy(centers),
        "visible": torch.from_numpy(visible),
        "ids": torch.tensor([o["id"] for o in gt["objects"]], dtype=torch.long),
    }
    if has_masks:
        out["masks"] = torch.from_numpy(masks)
    return out


class ClipDataset(Dataset):
    """Clips of one split: ``frames`` (T, 3, S, S) float in [0, 1], ``indices``, ``video``, ``gt``.

    With ``labels`` (a pseudo-label COCO file) each item also has ``targets``:
    per clip frame, the instance target (boxes, masks) at model resolution.

    ``gt`` (when the video has ground truth and ``with_gt``) holds per clip frame
    and object: ``boxes`` (x0, y0, x1, y1 at model resolution), ``centers``,
    ``visible``, ``ids`` and, where the source has them, ``masks``. It is for
    evaluation; the training stages must not read it.
    """

    def __init__(self, root: str | Path, split: str, cfg: ClipConfig | None = None, with_gt: bool = True,
                 seed: int = 0, labels: str | Path | None = None,
                 moving: Mapping[str, Mapping[int, float]] | None = None):
        self.cfg = cfg or ClipConfig()
        self.store = store.Store(root)
        self.with_gt = with_gt
        # Pseudo labels (a COCO file) give each clip frame its instance target, for L_seg.
        self.labels = CocoInstances(root, labels, self.cfg.size) if labels is not None else None
        self._label_index = self.labels.index() if self.labels is not None else {}
        self.seed = seed
        self.epoch = 0
        self.items: list[tuple[store.VideoRecord, list[int]]] = []
        self.too_short: list[str] = []
        for rec in self.store.videos(split):
            starts = valid_starts(rec.num_frames, self.cfg)
            if not starts:
                self.too_short.append(rec.name)
            elif self.cfg.starts == "all":
                self.items.extend((rec, [s]) for s in starts)
            else:
                self.items.append((rec, starts))
        # starts: motion: what moves in each clip (``moving``: opa.data.coco.moving_share of the pseudo labels).
        self.weights = motion_weights([(rec.name, st) for rec, st in self.items], self.cfg, moving, str(root))

    def set_epoch(self, epoch: int) -> None:
        """Random starts are drawn from (seed, epoch, index), so runs repeat."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def start_of(self, i: int) -> int:
        return draw_start(self.items[i][1], self.seed, self.epoch, i, self.weights[i])

    def __getitem__(self, i: int) -> dict[str, Any]:
        rec, _ = self.items[i]
        start = self.start_of(i)
        indices = clip_indices(start, self.cfg)
        frames = np.stack([resize_frame(self.store.read_frame(rec.name, fi), self.cfg.size) for fi in indices])
        item: dict[str, Any] = {
            "frames": torch.from_numpy(frames).permute(0, 3, 1, 2).float().div_(255.0),
            "indices": torch.tensor(indices, dtype=torch.long),
            "video": rec.name,
            "gt": None,
        }
        if self.labels is not None:
            item["targets"] = [
                self.labels.target(self._label_index[(rec.name, fi)]) if (rec.name, fi) in self._label_index
                else empty_target(self.cfg.size)
                for fi in indices
            ]
        if self.with_gt and rec.has_gt:
            gt = self.store.ground_truth(rec.name)
            item["gt"] = gt_at_frames(gt, indices, rec.height, rec.width, self.cfg.size)
        return item


def gt_since(gt: dict[str, torch.Tensor] | None, t: int) -> dict[str, torch.Tensor] | None:
    """A batch's ground truth from clip frame ``t`` on (frame t becomes frame 0): what a model that reads
    one input frame sees of a clip with ``t`` earlier context frames."""
    if gt is None or t == 0:
        return gt
    return {k: v if k in ("ids", "valid") else v[:, t:] for k, v in gt.items()}


def collate_clips(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack clips into a batch; ground truth padded to the most objects, with ``valid``."""
    batch: dict[str, Any] = {
        "frames": torch.stack([it["frames"] for it in items]),
        "indices": torch.stack([it["indices"] for it in items]),
        "video": [it["video"] for it in items],
        "gt": None,
    }
    if all("targets" in it for it in items):
        # targets[t][b]: frame t of clip b, the per-image list torchvision's detector takes.
        batch["targets"] = [list(per_t) for per_t in zip(*(it["targets"] for it in items))]
    gts = [it["gt"] for it in items]
    if all(g is not None for g in gts):
        n = max(g["ids"].shape[0] for g in gts)
        out: dict[str, torch.Tensor] = {}
        keys = set.intersection(*(set(g) for g in gts))
        for key in keys:
            padded = []
            for g in gts:
                v = g[key]
                dim = 0 if key == "ids" else 1
                pad = n - v.shape[dim]
                if pad:
                    shape = list(v.shape)
                    shape[dim] = pad
                    v = torch.cat([v, torch.zeros(shape, dtype=v.dtype)], dim=dim)
                padded.append(v)
            out[key] = torch.stack(padded)
        out["valid"] = torch.stack([torch.arange(n) < g["ids"].shape[0] for g in gts])
        batch["gt"] = out
    return batch
