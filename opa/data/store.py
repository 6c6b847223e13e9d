"""The on-disk dataset layout shared by every source (simulated, imported, CVP).

::

    ROOT/
      manifest.json              # what made it (producer, frame size), index of complete videos
      <stage>.yaml               # resolved config of each run that wrote here
      videos/<name>/
        video.json               # per-video metadata (source, seed, fps, size, split)
        frames/00000.png ...     # RGB frames, inspectable with any image viewer
        gt.json                  # optional ground truth (evaluation only, never training)
      labels/                    # pseudo labels, written by later stages

A video folder is written under a temporary name and renamed into place when
complete, so a folder with ``video.json`` is a finished video and an
interrupted job resumes by skipping those. ``manifest.json`` is rebuilt from
the folders, so shards of one job written by separate processes agree.

One folder holds the videos of one producer at one frame size: ``claim``
records both in ``manifest.json`` before the first video is written and
refuses a run that would mix in another producer's videos or other frame sizes.

Ground truth (``gt.json``)::

    {"objects": [{"id": 1, "shape": "cuboid", "color": "red", ...}],
     "frames": [[{"id": 1, "visible": true, "box": [x0, y0, x1, y1],
                  "mask": <COCO RLE or null>, "center": [x, y],
                  "position": [x, y, z] or null, "quaternion": [w, x, y, z] or null}, ...],
                ...]}

Boxes are in pixels of the stored frames, x1/y1 exclusive (``x1 - x0`` is the
width), taken from the visible mask where there is one.
"""
from __future__ import annotations

import os
import shutil
import uuid
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
from pycocotools import mask as mask_utils

from opa.io import atomic_write_json, commit_dir, read_image, read_json, write_image

FORMAT = "opa-dataset"
VERSION = 1
SPLITS = ("train", "val", "test")
FRAME_PATTERN = "{:05d}.png"
# What can make a dataset folder: (the command, what its videos are).
PRODUCERS = {
    "simulate": ("opa simulate", "simulated videos"),
    "import": ("opa import", "imported videos"),
    "cvp": ("opa import of a CVP release", "CVP-layout videos"),
}


class DatasetError(ValueError):
    """A dataset folder that is missing or malformed; the message names the file."""


@dataclass(frozen=True)
class VideoRecord:
    name: str
    split: str
    num_frames: int
    height: int
    width: int
    has_gt: bool
    num_objects: int | None = None  # objects in the ground truth, when there is one


# ---------------------------------------------------------------- masks and boxes


def encode_mask(mask: np.ndarray) -> dict[str, Any]:
    """A binary (H, W) mask as COCO RLE with ``counts`` as text (JSON-safe)."""
    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(rle["size"][0]), int(rle["size"][1])], "counts": rle["counts"].decode("ascii")}


def decode_mask(rle: dict[str, Any]) -> np.ndarray:
    """COCO RLE (text or bytes counts) to a bool (H, W) mask."""
    counts = rle["counts"]
    if isinstance(counts, str):
        counts = counts.encode("ascii")
    with warnings.catch_warnings():
        # pycocotools 2.0 predates numpy 2's __array__(copy=...) and warns on every call.
        warnings.simplefilter("ignore", DeprecationWarning)
        return mask_utils.decode({"size": list(rle["size"]), "counts": counts}).astype(bool)


def mask_box(mask: np.ndarray) -> list[int] | None:
    """Tight box ``[x0, y0, x1, y1]`` (x1, y1 exclusive) of a binary mask; None if empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    return [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1]


# ---------------------------------------------------------------- splits


def parse_splits(text: str | Sequence[float]) -> tuple[float, float, float]:
    """``"0.8,0.1,0.1"`` -> fractions of train/val/test, checked to sum to 1."""
    parts = [float(p) for p in text.split(",")] if isinstance(text, str) else [float(p) for p in text]
    if len(parts) != 3 or any(p < 0 for p in parts) or abs(sum(parts) - 1.0) > 1e-6:
        raise ValueError(f"splits must be three non-negative fractions summing to 1, got {text!r}")
    return parts[0], parts[1], parts[2]


def _split_bounds(n: int, fractions: Sequence[float]) -> list[int]:
    """Where ``n`` items are cut into the splits: rounded cumulative boundaries, so counts are never negative
    and sum to n."""
    return [0] + [int(round(n * x)) for x in np.cumsum(fractions)[:-1]] + [n]


def assign_splits(n: int, fractions: Sequence[float], seed: int) -> list[str]:
    """Split name of each of ``n`` videos: a seeded permutation cut by ``fractions``.

    Depends only on (n, fractions, seed), so every shard of a job agrees.
    """
    bounds = _split_bounds(n, fractions)
    order = np.random.default_rng(np.random.SeedSequence([seed, 0x5A17])).permutation(n)
    names = [""] * n
    for split, lo, hi in zip(SPLITS, bounds[:-1], bounds[1:]):
        for i in order[lo:hi]:
            names[int(i)] = split
    return names


def time_splits(n: int, fractions: Sequence[float]) -> list[str]:
    """Split name of each of ``n`` consecutive clips of one recording: contiguous blocks in time, train first,
    test last, cut at the same rounded boundaries as :func:`assign_splits`."""
    bounds = _split_bounds(n, fractions)
    return [split for split, lo, hi in zip(SPLITS, bounds[:-1], bounds[1:]) for _ in range(lo, hi)]


# ---------------------------------------------------------------- writing


def video_dir(root: Path, name: str) -> Path:
    return Path(root) / "videos" / name


def is_complete(root: Path, name: str) -> bool:
    return (video_dir(root, name) / "video.json").is_file()


def write_video(
    root: Path,
    name: str,
    frames: Iterable[np.ndarray],
    meta: dict[str, Any],
    gt: dict[str, Any] | None = None,
) -> Path:
    """Write one video folder atomically (temporary folder, then rename).

    ``frames`` are RGB uint8 (H, W, 3) arrays of one size; ``meta`` must hold
    ``split``. Returns the final folder.
    """
    root = Path(root)
    final = video_dir(root, name)
    tmp = final.parent / f".tmp-{name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    (tmp / "frames").mkdir(parents=True)
    try:
        n, size = 0, None
        for i, frame in enumerate(frames):
            if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
                raise ValueError(f"{name}: frame {i} is not an RGB uint8 image")
            if size is None:
                size = frame.shape[:2]
            elif frame.shape[:2] != size:
                raise ValueError(f"{name}: frame {i} has size {frame.shape[:2]}, expected {size}")
            write_image(tmp / "frames" / FRAME_PATTERN.format(i), frame)
            n += 1
        if n == 0:
            raise ValueError(f"{name}: no frames")
        if gt is not None:
            if len(gt["frames"]) != n:
                raise ValueError(f"{name}: ground truth has {len(gt['frames'])} frames, video has {n}")
            atomic_write_json(tmp / "gt.json", gt, indent=None)
        info = dict(meta, name=name, num_frames=n, height=int(size[0]), width=int(size[1]), has_gt=gt is not None,
                    num_objects=len(gt["objects"]) if gt is not None else None)
        atomic_write_json(tmp / "video.json", info)
        commit_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def clean_partial(root: Path) -> int:
    """Remove temporary folders left by an interrupted job; returns how many."""
    vids = Path(root) / "videos"
    stale = list(vids.glob(".tmp-*")) if vids.is_dir() else []
    for p in stale:
        shutil.rmtree(p, ignore_errors=True)
    return len(stale)


def _complete_videos(root: Path) -> list[dict[str, Any]]:
    """``video.json`` of every complete video folder under ``root``, by name."""
    vids = Path(root) / "videos"
    return [read_json(d / "video.json") for d in (sorted(vids.iterdir()) if vids.is_dir() else [])
            if not d.name.startswith(".") and (d / "video.json").is_file()]


def write_manifest(root: Path, **extra: Any) -> dict[str, Any]:
    """Rebuild ``manifest.json`` from the complete video folders under ``root``.

    Keys of the old manifest (``producer``, ``source``...) are kept unless
    ``extra`` replaces them; ``frame_size`` comes from the videos, or while
    there are none from ``extra`` or the old manifest (what ``claim`` recorded).
    """
    root = Path(root)
    old = read_json(root / "manifest.json") if (root / "manifest.json").is_file() else {}
    keys = ("name", "split", "num_frames", "height", "width", "has_gt", "num_objects")
    videos = [{k: info.get(k) for k in keys} for info in _complete_videos(root)]
    sizes = sorted({(v["height"], v["width"]) for v in videos})
    if not sizes:
        frame_size = extra.get("frame_size", old.get("frame_size"))
    else:
        frame_size = list(sizes[0]) if len(sizes) == 1 else [list(s) for s in sizes]
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        **{k: v for k, v in old.items() if k not in ("format", "version", "videos", "splits", "frame_size")},
        **extra,
        "frame_size": frame_size,
        "splits": {s: sum(v["split"] == s for v in videos) for s in SPLITS},
        "videos": videos,
    }
    atomic_write_json(root / "manifest.json", manifest)
    return manifest


@dataclass(frozen=True)
class Holding:
    """What a dataset folder holds: who made it, its frame sizes (height, width), its complete videos."""

    producer: str | None  # a key of PRODUCERS; None for a new or empty folder
    sizes: tuple[tuple[int, int], ...]
    videos: int
    recorded: bool  # manifest.json names the producer (folders made before it did are recognised by their files)


def _producer_of(info: dict[str, Any]) -> str:
    """The producer of one video, from its ``video.json`` (for folders made before manifests named it)."""
    kind = info.get("kind")
    return "simulate" if kind == "simulated" else "cvp" if kind == "cvp" else "import"


def holding(root: str | Path) -> Holding:
    """What ``root`` holds, from its manifest and video folders."""
    root = Path(root)
    path = root / "manifest.json"
    try:
        manifest = read_json(path) if path.is_file() else {}
    except ValueError as err:
        raise DatasetError(str(err)) from err
    infos = _complete_videos(root)
    sizes = {(int(i["height"]), int(i["width"])) for i in infos}
    if not sizes and manifest.get("frame_size"):
        sizes = {(int(manifest["frame_size"][0]), int(manifest["frame_size"][1]))}
    producer = manifest.get("producer")
    if producer is None:
        made = sorted({_producer_of(i) for i in infos})
        configs = [p for p, f in (("simulate", "simulate.yaml"), ("import", "import.yaml")) if (root / f).is_file()]
        found = made or configs
        producer = found[0] if len(found) == 1 else ("+".join(found) if found else None)
    return Holding(producer, tuple(sorted(sizes)), len(infos), "producer" in manifest)


def _what(producer: str) -> str:
    """The command(s) behind a producer key ("import+simulate" for a folder mixed before producers were recorded)."""
    return " and ".join(PRODUCERS[p][0] if p in PRODUCERS else p for p in producer.split("+"))


def _sizes_text(sizes: Sequence[tuple[int, int]]) -> str:
    return ", ".join(f"{w}x{h}" for h, w in sizes)


def claim(root: str | Path, producer: str, size: tuple[int, int] | None = None) -> Holding:
    """Make ``root`` a dataset of ``producer`` with (height, width) ``size`` frames, or refuse to mix.

    ``size`` None means the first frame written will fix it. A new folder is
    recorded in ``manifest.json`` before any video is written, so an
    interrupted run is recognised too. Raises ``DatasetError`` (one line: the
    folder, what it holds, how to proceed) when ``root`` holds another
    producer's videos or frames of another size. Returns what it held before.
    """
    root = Path(root)
    held = holding(root)
    holds = f"{root}: holds {held.videos} video(s) made by {_what(held.producer or producer)}"
    if held.sizes:
        holds += f" ({_sizes_text(held.sizes)} frames)"
    if held.producer is not None and held.producer != producer:
        raise DatasetError(f"{holds}; {_what(producer)} would mix {PRODUCERS[producer][1]} into it: "
                           f"choose another OUT or delete {root}")
    if len(held.sizes) > 1:
        raise DatasetError(f"{holds}, already mixed; choose another OUT or delete {root}")
    if size is not None and held.sizes and held.sizes[0] != tuple(size):
        raise DatasetError(f"{holds}; writing {_sizes_text([tuple(size)])} frames would mix sizes: "
                           f"choose another OUT, the same frame size, or delete {root}")
    if not held.recorded:
        root.mkdir(parents=True, exist_ok=True)
        fixed = held.sizes[0] if held.sizes else size
        write_manifest(root, producer=producer, frame_size=list(fixed) if fixed else None)
    return held


# ---------------------------------------------------------------- reading


class Store:
    """Read access to a dataset folder written by ``opa simulate`` or ``opa import``."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        path = self.root / "manifest.json"
        if not path.is_file():
            raise DatasetError(f"{path}: no manifest; is {self.root} a dataset made by `opa simulate` or `opa import`?")
        try:
            self.manifest = read_json(path)
        except ValueError as err:
            raise DatasetError(str(err)) from err
        if self.manifest.get("format") != FORMAT:
            raise DatasetError(f"{path}: not an opa dataset manifest (format={self.manifest.get('format')!r})")
        try:
            self.records = [VideoRecord(**v) for v in self.manifest["videos"]]
        except (KeyError, TypeError) as err:
            raise DatasetError(f"{path}: malformed video entry ({err})") from err
        self._by_name = {r.name: r for r in self.records}

    def videos(self, split: str | None = None) -> list[VideoRecord]:
        if split is not None and split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
        return [r for r in self.records if split is None or r.split == split]

    def record(self, name: str) -> VideoRecord:
        try:
            return self._by_name[name]
        except KeyError:
            raise DatasetError(f"{self.root}: no video named {name!r}") from None

    def frame_path(self, name: str, index: int) -> Path:
        rec = self.record(name)
        if not 0 <= index < rec.num_frames:
            raise IndexError(f"{name}: frame {index} out of range (video has {rec.num_frames})")
        return video_dir(self.root, name) / "frames" / FRAME_PATTERN.format(index)

    def read_frame(self, name: str, index: int) -> np.ndarray:
        return read_image(self.frame_path(name, index))

    def meta(self, name: str) -> dict[str, Any]:
        return read_json(video_dir(self.root, name) / "video.json")

    def ground_truth(self, name: str) -> dict[str, Any] | None:
        path = video_dir(self.root, name) / "gt.json"
        return read_json(path) if path.is_file() else None

    def labels_dir(self) -> Path:
        return self.root / "labels"
