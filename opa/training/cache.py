"""Stage 1 of the staged schedule: what the segmenter finds in each frame, computed once.

Training D and G on a frozen segmenter needs, per clip frame, only what the
segmenter gives: the objects' boxes x_seg, scores and patches p_seg = (f_seg,
m_seg), and the frame itself. A joint step recomputes them every time (Mask
R-CNN forward and backward on the input frame, forward on the future frames);
here they are computed once, stored as memory-mapped arrays, and read back, so
a D/G step costs only D and G.

Layout of ``RUN/cache/<key>/``::

    index.json    videos (name, split, first row, frame indices), shapes, what the key covers, "complete"
    frames.npy    (F, S, S, 3) uint8    frames at model resolution
    boxes.npy     (F, D, 4) float32     x_seg, xyxy pixels
    scores.npy    (F, D) float32        detection scores (ground truth: 1 where visible)
    count.npy     (F,) int16            objects in use per frame
    masks.npy     (F, D, R, R) float16  m_seg at R = max(patch, generator.mask_size)
    feats.npy     (F, D, C, P, P) float16  f_seg (RoIAlign features)
    motion.npy    (F, D, 2) float32     model.movers only: each object's motion since the cached frame before,
                                        px, as the flow measured it (opa.model.movers)
    by_motion.npy (F, D) bool           model.movers only: the rows found by their motion

``key`` hashes the segmenter's weights and settings, the dataset's manifest
and the cache's own settings, so a changed segmenter (stage 2 trains it) is
never read from a stale cache. An interrupted build resumes at the first
video not yet written.

Videos are cached validation split first, then training videos in an order fixed by
their names' hashes (a spread over the set, the same in every run). A build bounded in
time (``max_seconds``, from ``staged.cache.max_share``) stops after the video that
crosses the bound: the cache is then partial (``complete`` false, ``videos_done`` in
its index), the cached stages train on the videos it holds, and the next build with
the same key goes on where it stopped. So as the data grows, caching takes a bounded
share of a run's budget, not all of it.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from opa import config as config_lib
from opa.data import store
from opa.data.clips import (ClipConfig, clip_indices, draw_start, gt_at_frames, motion_weights, resize_frame,
                            valid_starts)
from opa.model.boxes import cxcywh_to_xyxy
from opa.io import atomic_write_json, read_json
from opa.model.entities import FrameObjects, patch_mask
from opa.model.opa import OPA
from opa.runtime import bf16_native
from opa.training.config import CacheConfig

_ARRAYS = ("frames", "boxes", "scores", "count", "masks", "feats")
_OPTIONAL = ("motion", "by_motion")  # only in the caches of models that need them


def _frames_key(clips: ClipConfig) -> dict[str, Any]:
    """What of a clip config decides the frames it reads: motion starts read the frames random ones do, and
    the key of a cache made before ``starts: motion`` existed stays valid."""
    d = config_lib.to_dict(clips)
    d.pop("motion_floor", None)
    if d.get("starts") == "motion":
        d["starts"] = "random"
    return d


def cache_key(model: OPA, manifest: Path, cfg: CacheConfig,
              clips: Mapping[str, Sequence[ClipConfig]] | None = None,
              windows: Mapping[str, Sequence[int]] | None = None) -> str:
    """A digest of everything the cached arrays depend on (``windows``: the frames ``cfg.window`` kept of each
    training video)."""
    h = hashlib.sha256()
    for name, tensor in sorted(model.segmenter.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    segmenter = config_lib.to_dict(model.cfg.segmenter)
    if segmenter.get("detect_size") is None:  # keys of caches made before the option existed stay valid
        segmenter.pop("detect_size", None)
    settings = {"segmenter": segmenter, "patch": model.cfg.dynamics.patch_size,
                "oracle": model.oracle, "every": cfg.every, "splits": list(cfg.splits)}
    if cfg.bf16:  # keys of caches made before the option existed stay valid
        settings["bf16"] = True
    if model.mask_resolution != model.cfg.dynamics.patch_size:  # likewise: masks kept finer than the patch
        settings["masks"] = model.mask_resolution
    if _movers(model):  # which movers are kept depends on the entities' min_score
        settings["movers"] = {"min_score": model.cfg.min_score, "limit": model.cfg.entities}
    if clips is not None:
        settings["clips"] = {split: [_frames_key(c) for c in cs] for split, cs in sorted(clips.items())}
    if cfg.window:  # keys of caches made before the option existed stay valid
        kept = {name: list(frames) for name, frames in sorted((windows or {}).items())}
        settings["window"] = {"frames": cfg.window, "kept": kept}
    h.update(json.dumps(settings, sort_keys=True).encode())
    h.update(manifest.read_bytes())
    return h.hexdigest()[:16]


def cached_frames(rec: store.VideoRecord, every: int, clips: Sequence[ClipConfig] | None = None) -> list[int]:
    """The frames cached of a video: every ``every``-th, or with ``clips`` only those some clip of theirs reads
    (fixed starts read 4 of a 16-frame video's 8 even frames: caching the rest would take half the bound)."""
    frames = range(0, rec.num_frames, every)
    if clips is None:
        return list(frames)
    used = {f for c in clips for s in valid_starts(rec.num_frames, c) for f in clip_indices(s, c)}
    return [f for f in frames if f in used]


def motion_window(frames: list[int], window: int, moving: Mapping[int, float] | None) -> list[int]:
    """The ``window`` consecutive entries of ``frames`` whose summed moving share (``moving``: frame -> share of
    the frame the flow saw move, :func:`opa.data.coco.moving_share`) is largest, the earliest of equals; all of
    ``frames`` when there are no more than ``window`` (``staged.cache.window``)."""
    if window <= 0 or len(frames) <= window:
        return frames
    share = np.array([(moving or {}).get(f, 0.0) for f in frames])
    sums = np.convolve(share, np.ones(window), mode="valid")
    first = int(np.argmax(sums > sums.max() - 1e-12))
    return frames[first:first + window]


def cache_order(videos: list[store.VideoRecord], splits: tuple[str, ...]) -> list[store.VideoRecord]:
    """The order videos are cached in: validation first (every cached stage validates on all of it), then the
    rest split by split, each in the order of its names' hashes, so that a partial cache spreads over the set."""
    def rank(rec: store.VideoRecord) -> tuple[int, int, str]:
        first = 0 if rec.split == "val" else 1 + splits.index(rec.split)
        return first, int(hashlib.sha1(rec.name.encode()).hexdigest()[:8], 16), rec.name

    return sorted(videos, key=rank)


def _movers(model: OPA) -> bool:
    return bool(model.cfg.movers) and not model.oracle


def _slots(model: OPA) -> int:
    """Rows per cached frame of the segmenter's detections, and with model.movers room for its movers."""
    return model.cfg.segmenter.detections_per_image + (model.cfg.entities if _movers(model) else 0)


@torch.no_grad()
def _objects(model: OPA, images: torch.Tensor, gt: dict[str, torch.Tensor] | None, slots: int, res: int,
             bf16: bool = False, before: torch.Tensor | None = None) -> list[tuple[np.ndarray, ...]]:
    """Per frame: boxes, scores, masks (at ``res``), feats (numpy) of its detections or, for the oracle, its
    ground truth; with model.movers and ``before`` (each image's frame before; the image itself where there
    is none) what moved joins them, and each row has two more: its motion since then, and whether it was
    found by it."""
    out = []
    if gt is None:
        with torch.autocast(images.device.type, dtype=torch.bfloat16, enabled=bf16):
            dets = model.segmenter.detect(images)
            if before is not None:
                dets = model.source.with_movers(dets, before, images)
        for d in dets:
            n = min(len(d), slots)
            row = (d.boxes[:n].float().numpy(), d.scores[:n].float().numpy(),
                   patch_mask(d.masks[:n].float(), res).numpy(), d.features[:n].float().numpy())
            if before is not None:
                row += (d.motion[:n].float().numpy(), d.by_motion[:n].numpy())
            out.append(row)
        return out
    # The oracle's entities are the ground-truth objects, one fixed slot each (encode_gt on every object).
    t, o = gt["visible"].shape
    batch = {k: v[:, None] for k, v in gt.items() if k != "ids"}
    batch["valid"] = torch.ones(t, o, dtype=torch.bool)
    ent, _ = model.encode_gt(images, batch, 0, torch.arange(o).expand(t, o))
    boxes = cxcywh_to_xyxy(ent.boxes, model.image_size)
    masks = ent.masks if res == model.cfg.dynamics.patch_size else ent.drawn
    for i in range(t):
        out.append((boxes[i].numpy(), ent.valid[i].float().numpy(), masks[i].numpy(), ent.feats[i].numpy()))
    return out


def build_cache(model: OPA, root: str | Path, run: str | Path, cfg: CacheConfig, log: Callable[[str], None] = print,
                max_seconds: float | None = None, clips: Mapping[str, Sequence[ClipConfig]] | None = None,
                moving: Mapping[str, Mapping[int, float]] | None = None) -> Path:
    """Run the segmenter (eval mode) over the cached frames of ``cfg.splits``; returns the cache folder.

    A complete cache with the same key is reused as it is; caches of other keys in
    ``run/cache`` are removed (they belong to a segmenter that no longer exists).
    ``max_seconds`` bounds this build: past it, the cache is left partial (see the module's doc).
    With ``cfg.window`` a training video keeps only its :func:`motion_window` of the frames, placed by
    ``moving`` (per video, :func:`opa.data.coco.moving_share` of the training split's pseudo labels).
    """
    root = Path(root)
    if not cfg.every or cfg.every < 1:
        raise ValueError(f"cache.every must be a positive frame step, got {cfg.every}")
    # A window must hold a whole training clip, or the cache would hold no clip at all.
    need = max(((c.span - 1) // cfg.every + 1 for c in (clips or {}).get("train", ())), default=0)
    if cfg.window and cfg.window < need:
        raise ValueError(f"staged.cache.window={cfg.window}: a training clip reads {need} cached frames, so a "
                         f"window must hold at least that many")
    if cfg.bf16 == "auto":
        cfg = replace(cfg, bf16=bf16_native())
    st = store.Store(root)
    videos = cache_order([rec for split in cfg.splits for rec in st.videos(split)], tuple(cfg.splits))
    if not videos:
        raise ValueError(f"{root}: no videos in splits {', '.join(cfg.splits)} to cache")
    # A video shorter than every clip the stages read has nothing to cache and is left out.
    listed = [(rec, cached_frames(rec, cfg.every, None if clips is None else clips.get(rec.split))) for rec in videos]
    if cfg.window:
        listed = [(rec, motion_window(frames, cfg.window, (moving or {}).get(rec.name)) if rec.split == "train"
                   else frames) for rec, frames in listed]
    # The windows follow the pseudo labels, which the key does not otherwise read.
    windows = {rec.name: frames for rec, frames in listed if rec.split == "train"} if cfg.window else None
    key = cache_key(model, root / "manifest.json", cfg, clips, windows)
    top = Path(run) / "cache"
    folder = top / key
    if (folder / "index.json").is_file() and read_json(folder / "index.json").get("complete"):
        return folder
    if top.is_dir():
        for stale in top.iterdir():
            if stale.is_dir() and stale.name != key:
                log(f"{stale}: a cache of another segmenter or dataset, removed")
                shutil.rmtree(stale)
    folder.mkdir(parents=True, exist_ok=True)
    listed = [(rec, frames) for rec, frames in listed if frames]
    if not listed:  # only with clips: every video has a frame 0
        spans = ", ".join(f"{split}: {max(c.span for c in cs)} frames" for split, cs in (clips or {}).items())
        raise ValueError(f"{root}: no video of splits {', '.join(cfg.splits)} is long enough for the clips the "
                         f"cached stages read ({spans})")
    videos = [rec for rec, _ in listed]
    size, patch, res = model.image_size, model.cfg.dynamics.patch_size, model.mask_resolution
    channels = model.cfg.dynamics.feature_channels
    oracle = model.oracle
    if oracle and not all(rec.has_gt for rec in videos):
        raise ValueError(f"{root}: opa-oracle needs ground truth, and some videos have none")
    slots = max(rec.num_objects for rec in videos) if oracle else _slots(model)
    movers = _movers(model)
    if movers and clips is not None:
        strides = {c.stride for cs in clips.values() for c in cs}
        if strides != {cfg.every}:
            raise ValueError(f"model.movers: the cache finds what moved between frames {cfg.every} apart "
                             f"(staged.cache.every) and the clips read frames {sorted(strides)} apart; set "
                             f"staged.cache.every to the clips' stride")
    index: dict[str, Any] = {"key": key, "data": str(root.resolve()), "oracle": oracle, "every": cfg.every,
                             "size": size, "patch": patch, "masks": res, "slots": slots, "videos": [],
                             "complete": False}
    row = 0
    for rec, frames in listed:
        index["videos"].append({"name": rec.name, "split": rec.split, "row": row, "frames": frames,
                                "num_frames": rec.num_frames})
        row += len(frames)
    shapes = {"frames": ((row, size, size, 3), np.uint8), "boxes": ((row, slots, 4), np.float32),
              "scores": ((row, slots), np.float32), "count": ((row,), np.int16),
              "masks": ((row, slots, res, res), np.float16),
              "feats": ((row, slots, channels, patch, patch), np.float16)}
    if movers:
        shapes["motion"] = ((row, slots, 2), np.float32)
        shapes["by_motion"] = ((row, slots), np.bool_)
    progress_path = folder / "progress.json"
    done = read_json(progress_path)["videos_done"] if progress_path.is_file() else 0
    mode = "r+" if done else "w+"
    arrays = {name: np.lib.format.open_memmap(folder / f"{name}.npy", mode=mode, dtype=dt, shape=shape)
              for name, (shape, dt) in shapes.items()}
    was_training = model.training
    model.eval()
    start = time.perf_counter()
    try:
        with tqdm(total=row, initial=sum(len(v["frames"]) for v in index["videos"][:done]), unit="frame",
                  desc="caching detections", dynamic_ncols=True) as bar:
            for vi in range(done, len(videos)):
                rec, entry = videos[vi], index["videos"][vi]
                frames = np.stack([resize_frame(st.read_frame(rec.name, f), size) for f in entry["frames"]])
                gt = gt_at_frames(st.ground_truth(rec.name), entry["frames"], rec.height, rec.width, size) if oracle else None
                images = torch.from_numpy(frames).permute(0, 3, 1, 2).float().div_(255.0)
                r0 = entry["row"]
                arrays["frames"][r0:r0 + len(frames)] = frames
                # model.movers: each frame's frame before is the cached one ``every`` before it (a first frame:
                # itself, so nothing moved).
                fs = entry["frames"]
                prev = [i - 1 if i and fs[i] - fs[i - 1] == cfg.every else i for i in range(len(fs))]
                for c0 in range(0, len(frames), cfg.batch_size):
                    sub = None if gt is None else {k: v[c0:c0 + cfg.batch_size] for k, v in gt.items() if k != "ids"}
                    before = images[prev[c0:c0 + cfg.batch_size]] if movers else None
                    found = _objects(model, images[c0:c0 + cfg.batch_size], sub, slots, res, cfg.bf16, before)
                    for i, (boxes, scores, masks, feats, *moved) in enumerate(found):
                        r, n = r0 + c0 + i, len(boxes)
                        arrays["count"][r] = n
                        arrays["boxes"][r, :n], arrays["scores"][r, :n] = boxes, scores
                        arrays["masks"][r, :n], arrays["feats"][r, :n] = masks, feats
                        if movers:
                            arrays["motion"][r, :n], arrays["by_motion"][r, :n] = moved
                    bar.update(len(found))
                for a in arrays.values():
                    a.flush()
                atomic_write_json(progress_path, {"videos_done": vi + 1})
                done = vi + 1
                # Past the bound, stop once the first split (the one trained on) has a video.
                trained_on = any(v.split == cfg.splits[0] for v in videos[:done])
                if (max_seconds is not None and time.perf_counter() - start >= max_seconds and done < len(videos)
                        and trained_on):
                    break
    finally:
        model.train(was_training)
    index["seconds"] = round(time.perf_counter() - start, 1)
    index["complete"] = done == len(videos)
    index["videos_done"] = done
    atomic_write_json(folder / "index.json", index)
    if index["complete"]:
        log(f"{folder}: {row} frames of {len(videos)} videos cached in {index['seconds']:.0f} s")
    else:
        frames_done = sum(len(v["frames"]) for v in index["videos"][:done])
        log(f"{folder}: caching bounded at {max_seconds:.0f} s: {frames_done} of {row} frames ({done} of "
            f"{len(videos)} videos) cached in {index['seconds']:.0f} s; the cached stages train on those, and the "
            f"next run with this segmenter goes on caching")
    return folder


class CachedClips(Dataset):
    """Clips of one split read from a cache: ``frames`` (T, 3, S, S) and their objects (T, D, ...).

    Starts and clip frames follow ``cfg`` as :class:`opa.data.clips.ClipDataset`'s do, restricted to
    the cached frames; random starts are drawn from (seed, epoch, index) in the same way.
    ``frames=False`` leaves the frames out (the dynamics stage reads only the objects), ``features=False``
    the patch features (a D that reads masks alone and carries the features: they are then (T, D, 0, P, P),
    and a batch reads a tenth of the bytes). ``moving``: for ``starts: motion``, as
    :class:`opa.data.clips.ClipDataset`'s.
    """

    def __init__(self, folder: str | Path, split: str, cfg: ClipConfig, seed: int = 0, frames: bool = True,
                 features: bool = True, moving: Mapping[str, Mapping[int, float]] | None = None):
        folder = Path(folder)
        index = read_json(folder / "index.json")
        done = len(index["videos"]) if index.get("complete") else index.get("videos_done", 0)
        if not done:
            raise ValueError(f"{folder}: an incomplete cache (no video cached yet)")
        every = index["every"]
        if cfg.stride % every or (cfg.starts == "fixed" and cfg.start % every):
            raise ValueError(f"clips with start {cfg.start} and stride {cfg.stride} need frames the cache "
                             f"skips (it holds every {every}th frame); set staged.cache.every to a divisor")
        self.cfg, self.seed, self.epoch = cfg, seed, 0
        skipped = {name for name, kept in (("frames", frames), ("feats", features)) if not kept}
        self.arrays = {name: np.load(folder / f"{name}.npy", mmap_mode="r") for name in _ARRAYS + _OPTIONAL
                       if name not in skipped and (name in _ARRAYS or (folder / f"{name}.npy").is_file())}
        self.patch = int(index["patch"])
        self.items: list[tuple[str, dict[int, int], list[int]]] = []
        # In the dataset's (name) order, as ClipDataset lists them, whatever order they were cached in.
        for v in sorted(index["videos"][:done], key=lambda v: v["name"]):
            if v["split"] != split:
                continue
            rows = {f: v["row"] + i for i, f in enumerate(v["frames"])}
            n = v.get("num_frames", v["frames"][-1] + 1)  # caches made before num_frames was kept
            starts = [s for s in valid_starts(n, cfg) if all(f in rows for f in clip_indices(s, cfg))]
            if cfg.starts == "all":
                self.items.extend((v["name"], rows, [s]) for s in starts)
            elif starts:
                self.items.append((v["name"], rows, starts))
        self.weights = motion_weights([(name, st) for name, _, st in self.items], cfg, moving, str(folder))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict[str, Any]:
        name, frame_rows, starts = self.items[i]
        start = draw_start(starts, self.seed, self.epoch, i, self.weights[i])
        rows = [frame_rows[f] for f in clip_indices(start, self.cfg)]
        a = {k: torch.from_numpy(np.ascontiguousarray(v[rows])) for k, v in self.arrays.items()}
        feats = a["feats"] if "feats" in a else torch.zeros(*a["scores"].shape, 0, self.patch, self.patch,
                                                             dtype=torch.float16)
        item = {"video": name, "indices": torch.tensor(clip_indices(start, self.cfg)), "boxes": a["boxes"],
                "scores": a["scores"], "count": a["count"].long(), "masks": a["masks"], "feats": feats}
        for name in _OPTIONAL:
            if name in a:
                item[name] = a[name]
        if "frames" in a:
            item["frames"] = a["frames"].permute(0, 3, 1, 2).float().div_(255.0)
        return item

def find_objects(model: OPA, clips: torch.Tensor) -> FrameObjects:
    """What a cache would hold for clips (B, T, 3, S, S) of the segmenter's detections, without a cache (with
    model.movers, what moved since each clip frame's frame before, the clips' frames a cache's frames apart)."""
    b, t = clips.shape[:2]
    slots = _slots(model)
    before = torch.cat([clips[:, :1], clips[:, :-1]], 1).flatten(0, 1) if _movers(model) else None
    was_training = model.training
    model.eval()
    try:
        found = _objects(model, clips.flatten(0, 1), None, slots, model.mask_resolution, before=before)
    finally:
        model.train(was_training)

    def padded(k: int) -> torch.Tensor:
        rows = [torch.from_numpy(np.asarray(f[k])) for f in found]
        out = rows[0].new_zeros(len(rows), slots, *rows[0].shape[1:])
        for i, r in enumerate(rows):
            out[i, :len(r)] = r
        return out.view(b, t, slots, *out.shape[2:])

    count = torch.tensor([len(f[0]) for f in found]).view(b, t)
    moved = (padded(4), padded(5)) if before is not None else (None, None)
    return FrameObjects(boxes=padded(0), scores=padded(1), masks=padded(2), feats=padded(3).half(), count=count,
                        motion=moved[0], by_motion=moved[1])


def frame_objects(batch: dict[str, Any]) -> FrameObjects:
    """A collated batch of :class:`CachedClips` items as the model's :class:`FrameObjects`."""
    return FrameObjects(boxes=batch["boxes"], scores=batch["scores"], masks=batch["masks"].float(),
                        feats=batch["feats"], count=batch["count"], motion=batch.get("motion"),
                        by_motion=batch.get("by_motion"))
