"""Pseudo ground-truth instance masks from motion (paper section "Instance Segmentation").

The paper adapts Mask R-CNN to a new environment without object annotation:
optical flow between consecutive frames is thresholded at 1% of the image
size, the remaining pixels are grouped into connected components, and the
convex hull of each component is a pseudo ground-truth mask of the single
class "object". The authors' implementation (as they describe it, "Pseudo ground
truth") computed flow at the model resolution of 112 px, used 8-connected
components and dropped components under 200 px.

Labels are computed at model resolution (``size``) but written at the stored
frames' resolution (hull points scaled by W/size, H/size and rasterised
there), so the COCO file matches the image files it points at::

    DATA/labels/
      pseudo_<split>.json        # COCO instances: images, annotations (RLE), one category
      quality_<split>.json       # agreement with ground truth, where the dataset has masks
      pseudo_label.yaml          # the resolved config of the run
      viz/*.png                  # frame t, frame t+1, flow magnitude, pseudo masks (paper Fig. 4)
      .partial/<split>/<video>.json   # per-video results, so an interrupted run resumes

Ground truth is read only to measure the labels' quality, never to make them.

Choices that differ from the authors', measured on 30 simulated videos
(``SimConfig(videos=30, seed=1)``, 930 frame pairs; "moved precision" is the
share of pseudo masks that match, one-to-one at IoU >= 0.5, an object that
moved):

* flow: DIS with a ``fine`` preset (opa.motion.flow). OpenCV's medium preset stops
  at half resolution, 56 px flow for 112 px frames, and smears the 10-30 px
  objects into blobs: moved precision 0.21 against 0.39 for ``fine``.
* ``min_area`` 100 px at 112, not the authors' 200: the simulated objects
  cover a median 80 px at 112 px, so 200 px drops most single moving objects
  and keeps mostly merged groups (moved precision 0.34, recall 0.05, against
  0.39 and 0.10 at 100 px).
* masks belong to frame t: forward flow lives on frame t's pixels (scored
  against frame t+1's objects instead, precision falls from 0.39 to 0.33).

What the rule cannot do: objects that touch and move together (the top of a
falling stack) form one connected moving region, hence one mask; a plain
block's interior gives the flow nothing to follow, so often only its edges
move. Even with perfect motion (the moved objects' true masks as the moving
pixels) the rule reaches a moved precision of only about 0.69 on these
scenes; the quality report prints that ceiling ("bound") beside the
flow-based numbers, and a "group" precision that credits a mask covering
touching objects that all moved.

``--split motion`` (the default; opa.motion.split) goes beyond the paper:
motion decides which pixels move, regions of one chromaticity decide where
one mover ends and the next begins. Its quality file scores the paper's rule
on the same flow too (``paper_rule``). Moved objects, precision / recall,
``--split none`` -> ``motion``: 200-video default-look training split
0.475 / 0.167 -> 0.913 / 0.489; the quickstart's hard-look training split
0.387 / 0.166 -> 0.904 / 0.598 (the set its settings were chosen on).

Background is not an object (beyond the paper, whose camera was still): a
moving region over ``max_area`` (0.5) of the frame is a camera pan or a
lighting change, and one whose flow the fitted camera motion explains
(median |flow - camera flow| under ``camera_tol``, 0.5 px, where the camera
moves it by more than that) moves as the camera does; both are dropped, also
where ``camera: auto`` left the flow as it was, and counted per limit. On the
simulator's still-camera video neither changes a label (6 hard-look videos:
the same 40 masks, bit for bit); on a panning one (6 videos, 58 masks) the
camera rule drops one, a block at rest; on a hand-held car recording
(carphone, 105 pairs) 5 of 131, a 58% hull over the person and the seat
among them.

This module holds the settings and labels a dataset (COCO files, resumable);
the rule itself is in opa.motion.hulls, the scoring against ground truth in
opa.motion.quality and the figures in opa.motion.figures.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

from tqdm import tqdm

from opa import config as config_lib
from opa.config import option
from opa.data import store
from opa.data.clips import resize_frame
from opa.io import atomic_write_json, read_json
from opa.motion.figures import write_viz
from opa.motion.flow import FlowConfig, FlowFn, flow_fn, raft_weights_path
from opa.motion.hulls import (BACKGROUND_LIMITS, drop_background, flow_at_model_size, hulls_from_flow, moving_hulls,
                              rasterize_hull, xywh)
from opa.motion.quality import split_quality
from opa.motion.split import SplitConfig

CATEGORY = {"id": 1, "name": "object"}


@dataclass
class PseudoLabelConfig:
    """Settings of ``opa pseudo-label``: the paper's rule; where the defaults differ from the authors', see the module notes.

    ``flow`` is nested: set it as ``flow.backend=raft`` (key=value) or under ``flow:`` in YAML.
    """

    flow: FlowConfig = field(default_factory=FlowConfig, metadata={"help": "optical flow settings (flow.backend=...)"})
    size: int = option(112, "model resolution in pixels (square) at which flow and masks are computed")
    threshold: float = option(0.01, "keep pixels whose flow magnitude exceeds this fraction of the image size "
                                    "(1.12 px at 112)")
    min_area: float = option(200 / 112**2, "drop components smaller than this fraction of the image "
                                           "(the authors' 200 px at 112)")
    connectivity: int = option(8, "pixel connectivity of components: 4 or 8")
    flow_size: int | None = option(None, "compute flow at this resolution (e.g. the stored 224 px) and average it "
                                         "down to size: finer flow for small objects; unset: at size")
    gap: int = option(1, "flow from frame t to t+gap: slow motion adds up over gap frames and clears the threshold "
                         "(masks stay frame t's; the last gap frames get none)")
    camera: Literal["still", "moving", "auto"] = option(
        "auto", "still: flow is the objects' motion (the paper); moving: the background's global motion (a RANSAC "
        "homography of the flow, opa.motion.camera) is taken out of the flow before the threshold; auto: taken out of "
        "a frame pair's flow where it moves an image corner by more than the threshold")
    max_area: float = option(0.5, "a mask covering more than this fraction of the image is background (a camera pan "
                                  "or a lighting change), not an object, and is dropped")
    camera_tol: float = option(0.5, "px at size; a mask whose flow the fitted camera motion explains (median "
                                    "|flow - camera flow| over its pixels under this, where the camera moves it by "
                                    "more) moves as the camera does: background, dropped, also where camera: auto "
                                    "left the flow as it was; 0: off (camera: still fits no camera motion)")
    split: Literal["none", "motion"] = option("motion", "none: the paper's rule, one mask per moving component; "
                                                        "motion: touching movers separated (opa.motion.split)")
    motion_split: SplitConfig = field(default_factory=SplitConfig,
                                      metadata={"help": "settings of --split motion (motion_split.cue=...)"})
    # A tuple, not a list: an immutable default, so `opa pseudo-label --help` can show it.
    splits: tuple[str, ...] = option(store.SPLITS, "splits to label, comma-separated")

    def __post_init__(self) -> None:
        if self.size < 8:
            raise ValueError(f"size must be >= 8, got {self.size}")
        if self.threshold <= 0 or self.min_area < 0:
            raise ValueError(f"threshold must be > 0 and min_area >= 0, got {self.threshold}, {self.min_area}")
        if not 0 < self.max_area <= 1:
            raise ValueError(f"max_area must be in (0, 1] (a fraction of the image), got {self.max_area}")
        if self.camera_tol < 0:
            raise ValueError(f"camera_tol must be >= 0 px (0: off), got {self.camera_tol}")
        if self.camera not in ("still", "moving", "auto"):
            raise ValueError(f"camera must be still, moving or auto, got {self.camera!r}")
        if self.split not in ("none", "motion"):
            raise ValueError(f"split must be none or motion, got {self.split!r}")
        if self.gap < 1 or (self.flow_size is not None and self.flow_size < 8):
            raise ValueError(f"gap must be >= 1 and flow_size >= 8 (or unset), got {self.gap}, {self.flow_size}")
        if self.connectivity not in (4, 8):
            raise ValueError(f"connectivity must be 4 or 8, got {self.connectivity}")
        self.splits = tuple(self.splits)  # a list from Python code compares equal to the saved, reloaded config
        bad = [s for s in self.splits if s not in store.SPLITS]
        if bad or not self.splits:
            raise ValueError(f"splits must be a non-empty list of {list(store.SPLITS)}, got {self.splits}")

    @property
    def threshold_px(self) -> float:
        return self.threshold * self.size

    @property
    def min_area_px(self) -> float:
        # 200 / 112**2 * 112**2 is 200.00000000000003: round away float noise so 200 px survives.
        return round(self.min_area * self.size * self.size, 6)


# ---------------------------------------------------------------- labelling a dataset


def _fingerprint(cfg: PseudoLabelConfig) -> dict[str, Any]:
    """The settings a video's labels depend on; a partial result made with others is redone."""
    d = config_lib.to_dict(cfg)
    d.pop("splits")
    return d


def pairs_of(num_frames: int, cfg: PseudoLabelConfig) -> int:
    """Frames of a video that get pseudo masks: those with a frame ``gap`` later."""
    return max(0, num_frames - cfg.gap)


def label_video(st: store.Store, rec: store.VideoRecord, cfg: PseudoLabelConfig, flow: FlowFn) -> dict[str, Any]:
    """Pseudo masks of every frame t of one video that has a frame ``gap`` later, from flow (t -> t+gap).

    Forward flow lives on frame t's pixels, so its hulls are masks of frame t.
    Returns the per-video partial result: per frame the hulls at model
    resolution, the annotations (RLE, area, box) at stored resolution and
    the hulls dropped as background (``dropped``, per limit).
    """
    size = cfg.size
    scale = (rec.width / size, rec.height / size)
    frames: list[dict[str, Any]] = []
    flow_s, moved = 0.0, 0
    dropped = dict.fromkeys(BACKGROUND_LIMITS, 0)
    stored = [st.read_frame(rec.name, t) for t in range(rec.num_frames)]
    for t in range(pairs_of(rec.num_frames, cfg)):
        cur = resize_frame(stored[t], size)
        t0 = time.perf_counter()
        raw = flow_at_model_size(stored[t], stored[t + cfg.gap], cfg, flow)
        flow_s += time.perf_counter() - t0
        found = moving_hulls(raw, cur, cfg)
        moved += found.compensated
        hulls, gone = found.hulls, found.dropped
        for k, n in gone.items():
            dropped[k] += n
        anns = []
        for hull in hulls:
            mask = rasterize_hull(hull, rec.height, rec.width, scale)
            box = xywh(mask)
            if box is not None:
                anns.append({"segmentation": store.encode_mask(mask), "area": int(mask.sum()), "bbox": box})
        entry = {"frame": t, "hulls": [h.tolist() for h in hulls], "annotations": anns, "dropped": gone}
        if cfg.split != "none":  # kept so the quality report compares both rules on the same flow (and limits)
            paper, _ = drop_background(hulls_from_flow(found.flow, cfg.threshold_px, cfg.min_area_px,
                                                       cfg.connectivity), raw, found.camera, cfg)
            entry["paper_hulls"] = [h.tolist() for h in paper]
        frames.append(entry)
    return {"video": rec.name, "config": _fingerprint(cfg), "width": rec.width, "height": rec.height,
            "frames": frames, "pairs": len(frames), "flow_seconds": flow_s, "camera_moved": moved,
            "dropped": dropped}


def coco_from_partials(st: store.Store, partials: list[dict[str, Any]]) -> dict[str, Any]:
    """One split's COCO instances file from its per-video results.

    Every frame with a successor is an image, with or without annotations:
    frames where nothing moved teach the segmenter what background looks like.
    """
    images, annotations = [], []
    for part in partials:
        for fr in part["frames"]:
            image_id = len(images) + 1
            rel = st.frame_path(part["video"], fr["frame"]).relative_to(st.root).as_posix()
            images.append({"id": image_id, "file_name": rel, "width": part["width"], "height": part["height"],
                           "video": part["video"], "frame": fr["frame"]})
            for ann in fr["annotations"]:
                annotations.append({"id": len(annotations) + 1, "image_id": image_id, "category_id": CATEGORY["id"],
                                    "segmentation": ann["segmentation"], "area": ann["area"], "bbox": ann["bbox"],
                                    "iscrowd": 0})
    # What the labels left out as background, per limit: a reader of the file sees why a big mover has no mask.
    dropped = {k: sum(p.get("dropped", {}).get(k, 0) for p in partials) for k in BACKGROUND_LIMITS}
    # How often the camera moved (camera: auto took its motion out): training reads it to model the camera.
    camera_moved = {"pairs": sum(p.get("camera_moved", 0) for p in partials), "of": sum(p["pairs"] for p in partials)}
    return {"info": {"description": "opa pseudo ground truth from optical flow (paper: Instance Segmentation)",
                     "rule": partials[0]["config"] if partials else None, "background_dropped": dropped,
                     "camera_moved": camera_moved},
            "images": images, "annotations": annotations, "categories": [dict(CATEGORY)]}


def camera_moved_share(coco: dict[str, Any]) -> float | None:
    """The share of a split's frame pairs in which the camera moved (its motion was taken out of the flow), from
    its pseudo-label file; None for files written before it was recorded, or with no pairs."""
    moved = coco.get("info", {}).get("camera_moved")
    if not moved or not moved.get("of"):
        return None
    return moved["pairs"] / moved["of"]


def _read_partial(path: Path) -> dict[str, Any] | None:
    """A video's earlier result, or None when there is none or it cannot be read (it is then redone)."""
    try:
        return read_json(path) if path.is_file() else None
    except ValueError:
        return None


def _label_split(st: store.Store, split: str, cfg: PseudoLabelConfig, get_flow: Callable[[], FlowFn],
                 log: Callable[[str], None]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Label (or resume) every video of a split; returns the partial results and run counts."""
    part_dir = st.labels_dir() / ".partial" / split
    recs = st.videos(split)
    fp = _fingerprint(cfg)
    partials, resumed, labelled, redone = [], 0, 0, 0
    pairs, flow_s, start = 0, 0.0, time.perf_counter()
    bar = tqdm(recs, unit="video", desc=f"pseudo-label {split}", disable=None)
    for rec in bar:
        path = part_dir / f"{rec.name}.json"
        part = _read_partial(path)
        if part is not None and part.get("config") == fp and part.get("pairs") == pairs_of(rec.num_frames, cfg):
            resumed += 1
        else:
            redone += part is not None
            part = label_video(st, rec, cfg, get_flow())
            atomic_write_json(path, part, indent=None)
            labelled += 1
            pairs += part["pairs"]
            flow_s += part["flow_seconds"]
            if not any(fr["annotations"] for fr in part["frames"]):
                background = sum(part["dropped"].values())
                log(f"{rec.name}: no pseudo masks: " + (
                    f"its {background} moving region(s) all background (max_area, camera_tol)" if background else
                    f"no motion above {cfg.threshold_px:.2f} px at {cfg.size} px"))
            bar.set_postfix(pairs_per_s=f"{pairs / max(time.perf_counter() - start, 1e-9):.1f}")
        partials.append(part)
    bar.close()
    if resumed:
        log(f"{split}: {resumed} video(s) already labelled, {labelled} labelled now")
    if redone:
        log(f"{split}: {redone} video(s) relabelled (labelled before with other settings or incompletely)")
    moved = sum(p.get("camera_moved", 0) for p in partials)
    if moved:
        log(f"{split}: the camera's motion taken out of the flow of {moved} of "
            f"{sum(p['pairs'] for p in partials)} frame pairs (camera: {cfg.camera})")
    dropped = {k: sum(p.get("dropped", {}).get(k, 0) for p in partials) for k in BACKGROUND_LIMITS}
    if any(dropped.values()):
        log(f"{split}: {sum(dropped.values())} moving region(s) dropped as background: {dropped['max_area']} over "
            f"max_area {cfg.max_area:g} of the image, {dropped['camera_tol']} moving as the camera does "
            f"(camera_tol {cfg.camera_tol:g} px)")
    return partials, {"videos": len(recs), "labelled": labelled, "resumed": resumed, "pairs": pairs,
                      "flow_seconds": flow_s, "camera_moved": moved, "background_dropped": dropped}


def label_dataset(root: str | Path, cfg: PseudoLabelConfig | None = None, log: Callable[[str], None] = print,
                  viz: int = 0) -> dict[str, Any]:
    """Pseudo-label every video of ``cfg.splits`` (paper section "Instance Segmentation").

    Writes ``labels/pseudo_<split>.json`` (COCO), ``labels/quality_<split>.json``
    where ground-truth masks exist, ``labels/pseudo_label.yaml`` and ``viz``
    figures. Resumable: finished videos are skipped. Returns per split the
    counts (``splits``; ``background_dropped``: the masks each background
    limit dropped, also in the COCO file's ``info``), quality (``quality``:
    None without ground-truth masks), ``viz`` paths, and timings:
    ``seconds`` in all, ``flow_seconds`` in optical flow, ``quality_seconds``
    comparing with ground truth, for the ``pairs`` frame pairs labelled by
    this run.
    """
    cfg = cfg or PseudoLabelConfig()
    st = store.Store(root)
    if cfg.flow.backend == "raft":
        raft_weights_path(cfg.flow)  # missing weights: fail now, in one line, not after the first video
    labels = st.labels_dir()
    labels.mkdir(parents=True, exist_ok=True)
    config_lib.save(cfg, labels / "pseudo_label.yaml")

    flow_holder: list[FlowFn] = []

    def get_flow() -> FlowFn:
        # Built on first use: a fully resumed run loads no RAFT model.
        if not flow_holder:
            flow_holder.append(flow_fn(cfg.flow))
        return flow_holder[0]

    start = time.perf_counter()
    result: dict[str, Any] = {"splits": {}, "quality": {}}
    all_partials: dict[str, list[dict[str, Any]]] = {}
    pairs, flow_s, quality_s = 0, 0.0, 0.0
    for split in cfg.splits:
        partials, counts = _label_split(st, split, cfg, get_flow, log)
        coco = coco_from_partials(st, partials)
        path = atomic_write_json(labels / f"pseudo_{split}.json", coco, indent=None)
        t0 = time.perf_counter()
        q = split_quality(st, partials, cfg, split, log)
        quality_s += time.perf_counter() - t0
        if q is not None:
            atomic_write_json(labels / f"quality_{split}.json", q)
        else:  # an earlier run's numbers would no longer describe these labels
            (labels / f"quality_{split}.json").unlink(missing_ok=True)
        result["splits"][split] = {**counts, "images": len(coco["images"]), "annotations": len(coco["annotations"]),
                                   "path": str(path)}
        result["quality"][split] = q
        all_partials[split] = partials
        pairs += counts["pairs"]
        flow_s += counts["flow_seconds"]
    if viz > 0:
        result["viz"] = [str(p) for p in write_viz(st, all_partials, cfg, viz, get_flow)]
    result["seconds"] = time.perf_counter() - start
    result["pairs"] = pairs  # frame pairs labelled by this run (resumed videos not counted)
    result["flow_seconds"] = flow_s
    result["quality_seconds"] = quality_s
    return result
