"""Import real videos into the opa dataset layout (see :mod:`opa.data.store`).

``import_source`` detects what SRC is and writes one dataset video per source
video (or per clip of it):

* a video file (.mp4 .avi .mov .webm .mkv), or a folder searched recursively
  for them, decoded with PyAV one frame at a time;
* a folder of frame images (.png .jpg .jpeg .bmp, natural order), or a folder
  whose subfolders each hold frame images (one video per subfolder); beside
  video files, every folder of frame images is a video too;
* the ShapeStacks release in the CVP/OPA layout (``frc_35/<video>/rgb-cam_1-NN.jpg``
  with ``cam_1.npy`` object centres and ``splits/<name>/{train,eval,test}.txt``),
  whose centres become CVP's fixed square boxes as ground truth.

Every video is written atomically by ``store.write_video``, so an interrupted
import resumes by skipping the finished folders without reading their source.
A source that cannot be read is reported and skipped; it never stops the rest,
but an import that adds nothing is an error. ``import.yaml`` holds the settings
the dataset's videos were made with; a later import into it must use the same.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from itertools import chain, islice
from pathlib import Path
from typing import Any, Iterable, Iterator, Literal

import numpy as np
from tqdm import tqdm

from opa import config as opa_config
from opa.config import option
from opa.data import store
from opa.data.fit import FitMode, check_mode, describe, fit_image, map_points
from opa.data.video import IMAGE_EXTS, VIDEO_EXTS, Frames, Log, count_video_frames, open_video, read_images
from opa.io import read_json

CVP_FRAMES = "frc_35"
CVP_GLOB = "rgb-cam_1-*.jpg"
CVP_CENTRES = "cam_1.npy"
CVP_SPLIT_FILES = (("train", "train"), ("eval", "val"), ("test", "test"))
CVP_REFERENCE_WIDTH = 224  # CVP's box half-size of 35 px is defined at this frame width



@dataclass
class ImportConfig:
    size: int | None = option(None, "frames become SIZE x SIZE (by fit); unset: the first video's shorter side "
                              "(crop), longer side (pad) or its own size (stretch)")
    fit: FitMode = option(
        "crop", "how a frame of another aspect ratio becomes the dataset's: crop (the centre part), pad (black "
        "bars) or stretch (each axis resized alone, the scene squashed)")
    every: int = option(1, "keep every k-th frame")
    clip_length: int | None = option(None, "cut videos into non-overlapping clips of this many kept frames")
    min_frames: int = option(11, "skip videos/clips shorter than this (paper clip: start 4 + stride 2 x 3 steps)")
    splits: str = option("0.8,0.1,0.1", "train,val,test fractions for sources without their own splits")
    split_by: Literal["auto", "video", "time"] = option(
        "auto", "video: each source video goes whole into one split (seeded); time: each source's clips are split "
        "in time, the first part train, then val, the last part test (no frame in two splits); auto: time when "
        "one video is cut into clips (--clip-length), video otherwise")
    seed: int = option(0, "seeds the split assignment")
    cvp_split: str | None = option(None, "CVP layout: which splits/<name>/ to use; unset = the only one")
    box_half: float = option(35.0, "CVP's square box half-size in px at 224 px, scaled with the frame")

    def __post_init__(self) -> None:
        check_config(self)


def check_config(cfg: ImportConfig) -> None:
    """Reject settings that would silently produce an empty or odd dataset."""
    if cfg.size is not None and cfg.size < 1:
        raise ValueError(f"size must be a positive number of pixels, got {cfg.size}")
    if cfg.every < 1:
        raise ValueError(f"every must be >= 1, got {cfg.every}")
    if cfg.min_frames < 1:
        raise ValueError(f"min_frames must be >= 1, got {cfg.min_frames}")
    if cfg.clip_length is not None and cfg.clip_length < cfg.min_frames:
        raise ValueError(
            f"clip_length={cfg.clip_length} is shorter than min_frames={cfg.min_frames}: every clip would be skipped"
        )
    check_mode(cfg.fit)
    if cfg.split_by == "time" and cfg.clip_length is None:
        raise ValueError("split_by=time needs clip_length: a video is split in time by its clips")
    if cfg.box_half <= 0:
        raise ValueError(f"box_half must be positive, got {cfg.box_half}")
    store.parse_splits(cfg.splits)


# ---------------------------------------------------------------- names and sorting


def natural_key(path: Path | str) -> list[Any]:
    """Sort key that puts frame2 before frame10 (digit runs compare as numbers)."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", str(path))]


def sanitise(name: str) -> str:
    """A folder-safe video name: only [A-Za-z0-9_.-]; no leading dot, which the store treats as hidden."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", name)
    if name.startswith("."):
        name = "_" + name[1:]
    return name or "video"


def unique_names(names: Iterable[str]) -> list[str]:
    """Sanitised names with ``_2``, ``_3``... appended where two sources would share one."""
    seen: set[str] = set()
    out = []
    for raw in names:
        base = name = sanitise(raw)
        k = 2
        while name in seen:
            name, k = f"{base}_{k}", k + 1
        seen.add(name)
        out.append(name)
    return out


def clip_name(base: str, index: int) -> str:
    return f"{base}_c{index:03d}"


# ---------------------------------------------------------------- detecting the source


def _visible(path: Path) -> bool:
    return not path.name.startswith(".")


def _files(folder: Path, exts: set[str], recursive: bool = False) -> list[Path]:
    pattern = folder.rglob("*") if recursive else folder.iterdir()
    found = [p for p in pattern if p.is_file() and p.suffix.lower() in exts and _visible(p)]
    return sorted(found, key=lambda p: natural_key(p.relative_to(folder)))


def _subfolders(folder: Path) -> list[Path]:
    return sorted((d for d in folder.iterdir() if d.is_dir() and _visible(d)), key=natural_key)


def _cvp_videos(folder: Path) -> list[Path]:
    return [d for d in _subfolders(folder) if any(d.glob(CVP_GLOB))]


def _cvp_layout(src: Path) -> tuple[Path, Path] | None:
    """(frames folder, splits folder) when SRC is the CVP release root or its frc_35/ folder."""
    if (src / CVP_FRAMES).is_dir():
        return src / CVP_FRAMES, src / "splits"
    if _cvp_videos(src):
        for splits in (src / "splits", src.parent / "splits"):
            if splits.is_dir():
                return src, splits
    return None


def detect(src: Path) -> tuple[list[tuple[str, Path]], Path | None]:
    """What SRC holds: ([(kind, source path)...], CVP splits folder or None).

    kind is "video-file" (a video file), "frames" (a folder of frame images)
    or "cvp" (a CVP video folder). Where SRC holds video files, every folder
    under it that holds frame images is a video as well.
    """
    if not src.exists():
        raise FileNotFoundError(f"{src}: no such file or folder")
    if src.is_file():
        if src.suffix.lower() in VIDEO_EXTS:
            return [("video-file", src)], None
        raise ValueError(f"{src}: not a video file (expected one of {', '.join(sorted(VIDEO_EXTS))})")
    cvp = _cvp_layout(src)
    if cvp is not None:
        return [("cvp", p) for p in _cvp_videos(cvp[0])], cvp[1]
    videos = _files(src, VIDEO_EXTS, recursive=True)
    if videos:
        folders = {p.parent for p in _files(src, IMAGE_EXTS, recursive=True)}
        items = [("video-file", p) for p in videos] + [("frames", d) for d in folders]
        return sorted(items, key=lambda item: natural_key(item[1].relative_to(src))), None
    if _files(src, IMAGE_EXTS):
        return [("frames", src)], None
    folders = [d for d in _subfolders(src) if _files(d, IMAGE_EXTS)]
    if folders:
        return [("frames", d) for d in folders], None
    raise ValueError(
        f"{src}: found no video files ({', '.join(sorted(VIDEO_EXTS))}), no frame images "
        f"({', '.join(sorted(IMAGE_EXTS))}) in it or its subfolders, and no CVP {CVP_FRAMES}/ layout"
    )


# ---------------------------------------------------------------- splits


def _cvp_split_dir(splits: Path, wanted: str | None) -> Path:
    """The splits/<name>/ folder to use; an error lists the choices when it is ambiguous."""
    if not splits.is_dir():
        raise ValueError(f"{splits}: CVP layout without a splits/ folder")
    names = [d.name for d in _subfolders(splits)]
    if wanted is not None:
        if wanted not in names:
            raise ValueError(f"{splits}: no split {wanted!r}; available: {', '.join(names) or 'none'}")
        return splits / wanted
    if len(names) != 1:
        listing = ", ".join(names) if names else "none"
        raise ValueError(f"{splits}: set cvp_split to one of the split folders ({listing})")
    return splits / names[0]


def read_cvp_splits(folder: Path, log: Log) -> dict[str, str]:
    """Video name -> our split ("eval" becomes "val"), from train/eval/test.txt in ``folder``."""
    split_of: dict[str, str] = {}
    for file_name, split in CVP_SPLIT_FILES:
        path = folder / f"{file_name}.txt"
        if not path.is_file():
            log(f"{path}: missing; no videos assigned to {split}")
            continue
        for line in path.read_text().splitlines():
            name = Path(line.strip()).name
            if not name:
                continue
            if name in split_of and split_of[name] != split:
                log(f"{path}: {name} is already listed as {split_of[name]}; keeping {split_of[name]}")
                continue
            split_of[name] = split
    return split_of


# ---------------------------------------------------------------- counting frames and CVP ground truth


def count_frames(kind: str, path: Path) -> int:
    """Frames a source holds, read without decoding (a video's packets): to split its clips in time before
    the first is written."""
    if kind == "frames":
        return len(_files(path, IMAGE_EXTS))
    if kind == "cvp":
        return len(list(path.glob(CVP_GLOB)))
    return count_video_frames(path)


def load_centres(folder: Path, num_frames: int, log: Log) -> np.ndarray | None:
    """CVP's (T, O, 2) normalised object centres, or None (with a message) when unusable."""
    path = folder / CVP_CENTRES
    if not path.is_file():
        log(f"{path}: missing; importing {folder.name} without ground truth")
        return None
    try:
        centres = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        log(f"{path}: unreadable ({err}); importing {folder.name} without ground truth")
        return None
    if centres.ndim != 3 or centres.shape[2] != 2 or not np.issubdtype(centres.dtype, np.number):
        log(f"{path}: shape {centres.shape}, expected (T, objects, 2); importing {folder.name} without ground truth")
        return None
    if centres.shape[0] != num_frames:
        log(f"{path}: {centres.shape[0]} frames of centres but {num_frames} images; importing {folder.name} without ground truth")
        return None
    return centres.astype(np.float64)


def gt_frame(centres: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int], box_half: float,
             how: str) -> list[dict[str, Any]]:
    """Ground truth of one frame: CVP's fixed square box around each projected centre.

    The half-size is given at 224 px wide and scales with the source's width so
    boxes cover the same part of the scene at any resolution; centres and boxes
    follow the frame as ``how`` fits it from ``src_hw`` to ``dst_hw``.
    """
    (h, w) = src_hw
    half = box_half * w / CVP_REFERENCE_WIDTH
    objects = []
    for o, (x, y) in enumerate(centres):
        c = np.array([float(x) * w, float(y) * h])
        (cx, cy), (x0, y0), (x1, y1) = map_points(np.stack([c, c - half, c + half]), src_hw, dst_hw, how)
        objects.append({
            "id": o + 1, "visible": True, "box": [x0, y0, x1, y1], "mask": None,
            "center": [cx, cy], "position": None, "quaternion": None,
        })
    return objects


# ---------------------------------------------------------------- writing


def dataset_size(frame_hw: tuple[int, int], how: str) -> tuple[int, int]:
    """The frame size of a dataset whose size is unset, from its first frame: square for crop and pad."""
    h, w = frame_hw
    if how == "crop":
        return min(h, w), min(h, w)
    if how == "pad":
        return max(h, w), max(h, w)
    return h, w


def _first_only(log: Log) -> Log:
    """A logger that passes on only its first message: one resize note per source, not per frame or clip."""
    said: list[str] = []

    def say(msg: str) -> None:
        if not said:
            said.append(msg)
            log(msg)

    return say


def write_one(
    out: Path,
    name: str,
    frames: Iterable[tuple[int, np.ndarray]],
    meta: dict[str, Any],
    centres: np.ndarray | None,
    box_half: float,
    dataset: dict[str, Any],
    note_resize: Log,
    how: str,
) -> None:
    """Write one dataset video, streaming; the first frame written fixes the dataset size if unset.

    ``store.write_video`` reads ``meta`` and ``gt`` only after it has consumed
    every frame, so the kept indices and ground-truth frames recorded while
    streaming are complete by the time they are saved.
    """
    kept: list[int] = []
    gt = None if centres is None else {
        "objects": [{"id": o + 1, "shape": None, "color": None} for o in range(centres.shape[1])],
        "frames": [],
    }

    def stream() -> Iterator[np.ndarray]:
        for index, frame in frames:
            if dataset["size"] is None:
                dataset["size"] = dataset_size(frame.shape[:2], how)
            src_hw = frame.shape[:2]
            if src_hw != dataset["size"]:
                note_resize(f"{meta['source']}: {describe(src_hw, dataset['size'], how)}")
                frame = fit_image(frame, dataset["size"], how)
            kept.append(index)
            if gt is not None:
                gt["frames"].append(gt_frame(centres[index], src_hw, frame.shape[:2], box_half, how))
            yield np.ascontiguousarray(frame)

    store.write_video(out, name, stream(), dict(meta, source_frames=kept), gt)


def _skip(summary: dict[str, list], source: str, reason: str, log: Log) -> None:
    log(f"{source}: skipped, {reason}")
    summary["skipped"].append({"source": source, "reason": reason})


def _too_short(count: int, cfg: ImportConfig) -> str:
    if count == 0:
        return "no frames could be read"
    kept = f" (keeping every {cfg.every})" if cfg.every > 1 else ""
    return f"{count} frames{kept}, fewer than min_frames={cfg.min_frames}"


def import_whole(out: Path, name: str, frames: Frames, meta: dict[str, Any], centres: np.ndarray | None,
                 cfg: ImportConfig, dataset: dict[str, Any], log: Log, summary: dict[str, list]) -> None:
    """One source as one video; only the first min_frames frames are held before writing starts."""
    head = list(islice(frames, cfg.min_frames))
    if len(head) < cfg.min_frames:
        _skip(summary, meta["source"], _too_short(len(head), cfg), log)
        return
    write_one(out, name, chain(head, frames), meta, centres, cfg.box_half, dataset, _first_only(log), cfg.fit)
    summary["imported"].append(name)


def import_clips(out: Path, base: str, frames: Frames, meta: dict[str, Any], centres: np.ndarray | None,
                 cfg: ImportConfig, dataset: dict[str, Any], log: Log, summary: dict[str, list],
                 done: int, splits: list[str] | None = None) -> None:
    """One source cut into clips ``<base>_c000``...; the first ``done`` clips exist already.

    ``splits``: clip i's split (split in time); a clip past its end goes to the last one; None: every
    clip in ``meta``'s split.

    A clip is written only once the next full clip is read (or the source
    ends), so its ``last_clip`` flag is known and a resumed import can tell a
    finished source from an interrupted one without reading it.
    """
    length = cfg.clip_length
    assert length is not None
    note_resize = _first_only(log)
    count, clips, buffer = 0, 0, []
    pending: list[tuple[int, np.ndarray]] | None = None

    def flush(clip: list[tuple[int, np.ndarray]], index: int, last: bool) -> None:
        if index >= done:
            name = clip_name(base, index)
            split = meta["split"] if not splits else splits[min(index, len(splits) - 1)]
            write_one(out, name, iter(clip), dict(meta, clip_index=index, last_clip=last, split=split),
                      centres, cfg.box_half, dataset, note_resize, cfg.fit)
            summary["imported"].append(name)

    for item in frames:
        count += 1
        buffer.append(item)
        if len(buffer) == length:
            if pending is not None:
                flush(pending, clips - 1, last=False)
            pending, buffer, clips = buffer, [], clips + 1
    if pending is not None:
        flush(pending, clips - 1, last=True)
    elif count < cfg.min_frames:
        _skip(summary, meta["source"], _too_short(count, cfg), log)
    else:
        _skip(summary, meta["source"], f"{count} frames, fewer than clip_length={length}", log)


# ---------------------------------------------------------------- resuming


def finished_outputs(out: Path, name: str, cfg: ImportConfig) -> tuple[list[str], bool]:
    """Complete dataset videos of one source and whether that source is entirely done."""
    if cfg.clip_length is None:
        return ([name], True) if store.is_complete(out, name) else ([], False)
    names = []
    while store.is_complete(out, clip_name(name, len(names))):
        names.append(clip_name(name, len(names)))
    if not names:
        return [], False
    last = read_json(store.video_dir(out, names[-1]) / "video.json").get("last_clip", False)
    return names, bool(last)


# ---------------------------------------------------------------- the importer


def _check_same_settings(out: Path, cfg: ImportConfig) -> None:
    """Refuse settings other than those the dataset's videos were imported with (``import.yaml``).

    ``size`` is left to ``store.claim``, which compares it with the stored
    frames (unset: new videos are resized to them).
    """
    path = out / "import.yaml"
    if not path.is_file():
        return
    old, new = opa_config.to_dict(opa_config.load(ImportConfig, path)), opa_config.to_dict(cfg)
    diff = [k for k in new if k != "size" and old.get(k) != new[k]]
    if diff:
        changes = ", ".join(f"{k}: {old.get(k)} -> {new[k]}" for k in diff)
        raise ValueError(f"{path}: {out} was imported with other settings ({changes}); "
                         f"import with the same settings, choose another OUT, or delete {out}")


def _source_record(out: Path, src: Path) -> dict[str, Any]:
    """Manifest keys naming what was imported: the first SRC, and every SRC in order."""
    old = read_json(out / "manifest.json")
    sources = list(old.get("sources") or ([old["source"]] if old.get("source") else []))
    if str(src) not in sources:
        sources.append(str(src))
    return {"source": sources[0], "sources": sources}


def _nothing_imported(src: Path, out: Path, summary: dict[str, list], before: store.Holding, existed: bool) -> None:
    """Raise for an import that added no video; what it started in a folder without videos is removed."""
    skipped = summary["skipped"]
    if len(skipped) == 1:
        one = skipped[0]
        why = one["reason"] if one["source"] == str(src) else f"{one['source']}: {one['reason']}"
    else:
        why = f"all {len(skipped)} sources skipped, each named above"
    if before.videos:
        where = f"{out} keeps its {before.videos} video(s)"
    else:
        for name in ("manifest.json", "import.yaml"):
            (out / name).unlink(missing_ok=True)
        for folder in [out / "videos"] + ([] if existed else [out]):
            try:
                folder.rmdir()  # only when empty: nothing else is ever deleted
            except OSError:
                pass
        where = f"no dataset written to {out}"
    raise ValueError(f"{src}: nothing imported ({why}); {where}")


# In a source's split slot: not a split, but "its clips are split in time by --splits" (clip_splits).
IN_TIME = "in time"


def _sources(items: list[tuple[str, Path]], splits_dir: Path | None, cfg: ImportConfig,
             log: Log) -> tuple[list[tuple[str, str, Path, str]], list[dict[str, str]]]:
    """(name, kind, path, split) of every source video, plus those skipped for having no split."""
    paths = [p for _, p in items]
    if splits_dir is not None:
        folder = _cvp_split_dir(splits_dir, cfg.cvp_split)
        split_of = read_cvp_splits(folder, log)
        listed = [p for p in paths if p.name in split_of]
        skipped = []
        for p in paths:
            if p.name not in split_of:
                reason = f"not listed in {folder}/{{train,eval,test}}.txt"
                log(f"{p}: skipped, {reason}")
                skipped.append({"source": str(p), "reason": reason})
        names = unique_names(p.name for p in listed)
        return [(n, "cvp", p, split_of[p.name]) for n, p in zip(names, listed)], skipped
    stems = [p.stem if kind == "video-file" else p.resolve().name for kind, p in items]
    if split_in_time(cfg, len(items)):
        return [(n, kind, p, IN_TIME) for n, (kind, p) in zip(unique_names(stems), items)], []
    splits = store.assign_splits(len(items), store.parse_splits(cfg.splits), cfg.seed)
    return [(n, kind, p, split) for n, (kind, p), split in zip(unique_names(stems), items, splits)], []


def split_in_time(cfg: ImportConfig, sources: int) -> bool:
    """Whether each source's clips are split in time (split_by time, or auto with one source cut into clips)."""
    return cfg.split_by == "time" or (cfg.split_by == "auto" and cfg.clip_length is not None and sources == 1)


def clip_splits(kind: str, path: Path, cfg: ImportConfig, log: Log) -> list[str]:
    """The split of each clip of a source split in time: contiguous blocks by ``cfg.splits``."""
    assert cfg.clip_length is not None
    frames = count_frames(kind, path)
    clips = -(-frames // cfg.every) // cfg.clip_length
    splits = store.time_splits(max(clips, 1), store.parse_splits(cfg.splits))
    counts = ", ".join(f"{k} {splits.count(k)}" for k in store.SPLITS)
    log(f"{path}: {clips} clips of {cfg.clip_length} frames split in time ({counts})")
    return splits


def _open_source(kind: str, path: Path, cfg: ImportConfig, log: Log) -> tuple[float | None, Frames, np.ndarray | None]:
    """(fps, frames, CVP centres or None) of one source video."""
    if kind == "video-file":
        fps, frames = open_video(path, cfg.every, log)
        return fps, frames, None
    if kind == "frames":
        return None, read_images(_files(path, IMAGE_EXTS), cfg.every), None
    images = sorted(path.glob(CVP_GLOB), key=natural_key)
    return None, read_images(images, cfg.every), load_centres(path, len(images), log)


def import_source(src: str | Path, out: str | Path, cfg: ImportConfig, log: Log = print) -> dict:
    """Import SRC (video file(s), frame folder(s) or the CVP release) into the dataset at OUT.

    Returns {"imported": [names], "skipped": [{"source", "reason"}], "resumed": [names]}.
    Raises ValueError when OUT holds other videos or was imported with other
    settings, and when nothing was imported (a new dataset is then not left behind).
    """
    check_config(cfg)
    src, out = Path(src), Path(out)
    items, splits_dir = detect(src)
    sources, skipped = _sources(items, splits_dir, cfg, log)
    existed = out.exists()
    wanted = (cfg.size, cfg.size) if cfg.size is not None else None
    before = store.claim(out, "import" if splits_dir is None else "cvp", wanted)
    _check_same_settings(out, cfg)
    if not (out / "import.yaml").is_file():  # written once: it stays true to every video kept
        opa_config.save(cfg, out / "import.yaml")
    stale = store.clean_partial(out)
    if stale:
        log(f"{out / 'videos'}: removed {stale} unfinished video folder(s) of an interrupted run")
    dataset = {"size": before.sizes[0] if before.sizes else wanted}
    summary: dict[str, list] = {"imported": [], "skipped": skipped, "resumed": []}
    try:
        for name, kind, path, split in tqdm(sources, desc="import", unit="video", disable=None):
            done, finished = finished_outputs(out, name, cfg)
            summary["resumed"].extend(done)
            if finished:
                continue
            try:
                fps, frames, centres = _open_source(kind, path, cfg, log)
                meta = {"split": split, "source": str(path), "fps": fps, "kind": kind, "every": cfg.every}
                if kind == "cvp":
                    meta["source_name"] = path.name
                if cfg.clip_length is None:
                    import_whole(out, name, frames, meta, centres, cfg, dataset, log, summary)
                else:
                    in_time = clip_splits(kind, path, cfg, log) if split == IN_TIME else None
                    import_clips(out, name, frames, meta, centres, cfg, dataset, log, summary, len(done), in_time)
            except Exception as err:  # one unreadable source must not stop the others
                _skip(summary, str(path), f"could not be read ({type(err).__name__}: {err})", log)
    finally:
        added = bool(summary["imported"] or summary["resumed"])
        store.write_manifest(out, **(_source_record(out, src) if added else {}))
    if not added:
        _nothing_imported(src, out, summary, before, existed)
    return summary
