"""Pseudo ground-truth instance masks from motion (paper section "Instance Segmentation").

The paper adapts Mask R-CNN to a new environment without object annotation:
optical flow between consecutive frames is thresholded at 1% of the image
size, the remaining pixels are grouped into connected components, and the
convex hull of each component is a pseudo ground-truth mask of the single
class "object". The authors' implementation (method notes, "Pseudo ground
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
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment
from tqdm import tqdm

from opa.motion import camera
from opa import config as config_lib
from opa.config import option
from opa.data import store
from opa.data.clips import resize_frame
from opa.motion.flow import FlowConfig, FlowFn, flow_fn, raft_weights_path
from opa.motion.split import SplitConfig, split_moving
from opa.io import atomic_write_bytes, atomic_write_json, encode_png, read_json

CATEGORY = {"id": 1, "name": "object"}
MATCH_IOU = 0.5  # a pseudo mask and a ground-truth object match at IoU >= 0.5 (COCO's loosest AP threshold)
MOVED_DEGREES = 5.0  # an orientation change above this counts as motion even if the centre stays put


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


# ---------------------------------------------------------------- the rule (pure functions)


def hulls_from_flow(flow: np.ndarray, threshold_px: float, min_area_px: float, connectivity: int = 8) -> list[np.ndarray]:
    """Convex hulls (K, 2) int32 (x, y) of the moving components of a flow field.

    The paper's rule: flow magnitude > ``threshold_px``, connected components,
    components with fewer than ``min_area_px`` pixels dropped, each remaining
    component's convex hull. Hulls are in the flow's pixel coordinates, in
    component label order (top-left first), so they can be rasterised at any
    resolution (:func:`rasterize_hull`).
    """
    moving = (np.hypot(flow[..., 0], flow[..., 1]) > threshold_px).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(moving, connectivity=connectivity)
    hulls = []
    for i in range(1, n):  # label 0 is the still background
        if stats[i, cv2.CC_STAT_AREA] < min_area_px:
            continue
        points = cv2.findNonZero((labels == i).astype(np.uint8))
        hulls.append(cv2.convexHull(points).reshape(-1, 2).astype(np.int32))
    return hulls


def rasterize_hull(hull: np.ndarray, height: int, width: int, scale: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """A filled convex hull as a bool (height, width) mask, its points scaled by ``scale`` (sx, sy).

    Pixel centres map to pixel centres ((p + 0.5) * s - 0.5), so a hull from
    112 px flow lands on the same image region at 224 px; at scale 1 this is
    exactly ``cv2.fillConvexPoly`` of the hull.
    """
    pts = (hull.astype(np.float64) + 0.5) * np.asarray(scale, np.float64) - 0.5
    mask = np.zeros((height, width), np.uint8)
    # 4 fractional bits: cv2 rasterises sub-pixel vertices instead of rounding them away.
    cv2.fillConvexPoly(mask, np.round(pts * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def frame_hulls(flow: np.ndarray, frame: np.ndarray, cfg: PseudoLabelConfig) -> list[np.ndarray]:
    """Hulls (K, 2) int32 (x, y) of one frame's pseudo masks by ``cfg.split``: the paper's rule or movers split.

    ``frame`` is frame t (RGB uint8) at the flow's size; ``--split none`` ignores it.
    """
    if cfg.split == "none":
        return hulls_from_flow(flow, cfg.threshold_px, cfg.min_area_px, cfg.connectivity)
    moving = np.hypot(flow[..., 0], flow[..., 1]) > cfg.threshold_px
    parts = split_moving(moving, flow, frame, cfg.motion_split, cfg.min_area_px, cfg.connectivity)
    return [cv2.convexHull(cv2.findNonZero(p.astype(np.uint8))).reshape(-1, 2).astype(np.int32) for p in parts]


def masks_from_flow(flow: np.ndarray, threshold_px: float, min_area_px: float, connectivity: int = 8) -> list[np.ndarray]:
    """Pseudo ground-truth masks (bool, the flow's size) of one frame: filled convex hulls of moving components."""
    h, w = flow.shape[:2]
    return [rasterize_hull(hull, h, w) for hull in hulls_from_flow(flow, threshold_px, min_area_px, connectivity)]


def xywh(mask: np.ndarray) -> list[int] | None:
    """COCO box [x, y, width, height] of a mask; None when empty."""
    box = store.mask_box(mask)
    return None if box is None else [box[0], box[1], box[2] - box[0], box[3] - box[1]]


# ---------------------------------------------------------------- labelling a dataset


def _fingerprint(cfg: PseudoLabelConfig) -> dict[str, Any]:
    """The settings a video's labels depend on; a partial result made with others is redone."""
    d = config_lib.to_dict(cfg)
    d.pop("splits")
    return d


def flow_at_model_size(a: np.ndarray, b: np.ndarray, cfg: PseudoLabelConfig, flow: FlowFn) -> np.ndarray:
    """Flow (size, size, 2) in model pixels between two stored frames, computed at ``cfg.flow_size`` (or size)."""
    fs = cfg.flow_size or cfg.size
    f = flow(resize_frame(a, fs), resize_frame(b, fs))
    if fs == cfg.size:
        return f
    # Area-averaged down, and the vectors rescaled to model pixels.
    return cv2.resize(f, (cfg.size, cfg.size), interpolation=cv2.INTER_AREA) * (cfg.size / fs)


def object_flow(flow: np.ndarray, cfg: PseudoLabelConfig) -> tuple[np.ndarray, bool]:
    """``flow`` less the camera's motion as ``cfg.camera`` says, and whether any was taken out."""
    if cfg.camera == "still":
        return flow, False
    hom = camera.fit_motion(flow)
    if cfg.camera == "auto" and camera.corner_shift(hom, *flow.shape[:2]) <= cfg.threshold_px:
        return flow, False
    return camera.residual_flow(flow, hom), True


def pairs_of(num_frames: int, cfg: PseudoLabelConfig) -> int:
    """Frames of a video that get pseudo masks: those with a frame ``gap`` later."""
    return max(0, num_frames - cfg.gap)


def label_video(st: store.Store, rec: store.VideoRecord, cfg: PseudoLabelConfig, flow: FlowFn) -> dict[str, Any]:
    """Pseudo masks of every frame t of one video that has a frame ``gap`` later, from flow (t -> t+gap).

    Forward flow lives on frame t's pixels, so its hulls are masks of frame t.
    Returns the per-video partial result: per frame the hulls at model
    resolution and the annotations (RLE, area, box) at stored resolution.
    """
    size = cfg.size
    scale = (rec.width / size, rec.height / size)
    frames: list[dict[str, Any]] = []
    flow_s, moved = 0.0, 0
    stored = [st.read_frame(rec.name, t) for t in range(rec.num_frames)]
    for t in range(pairs_of(rec.num_frames, cfg)):
        cur = resize_frame(stored[t], size)
        t0 = time.perf_counter()
        f, compensated = object_flow(flow_at_model_size(stored[t], stored[t + cfg.gap], cfg, flow), cfg)
        flow_s += time.perf_counter() - t0
        moved += compensated
        hulls = frame_hulls(f, cur, cfg)
        anns = []
        for hull in hulls:
            mask = rasterize_hull(hull, rec.height, rec.width, scale)
            box = xywh(mask)
            if box is not None:
                anns.append({"segmentation": store.encode_mask(mask), "area": int(mask.sum()), "bbox": box})
        entry = {"frame": t, "hulls": [h.tolist() for h in hulls], "annotations": anns}
        if cfg.split != "none":  # kept so the quality report compares both rules on the same flow
            entry["paper_hulls"] = [h.tolist() for h in hulls_from_flow(f, cfg.threshold_px, cfg.min_area_px,
                                                                        cfg.connectivity)]
        frames.append(entry)
    return {"video": rec.name, "config": _fingerprint(cfg), "width": rec.width, "height": rec.height,
            "frames": frames, "pairs": len(frames), "flow_seconds": flow_s, "camera_moved": moved}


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
    return {"info": {"description": "opa pseudo ground truth from optical flow (paper: Instance Segmentation)",
                     "rule": partials[0]["config"] if partials else None},
            "images": images, "annotations": annotations, "categories": [dict(CATEGORY)]}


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
                log(f"{rec.name}: no motion above {cfg.threshold_px:.2f} px at {cfg.size} px; no pseudo masks")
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
    return partials, {"videos": len(recs), "labelled": labelled, "resumed": resumed, "pairs": pairs,
                      "flow_seconds": flow_s, "camera_moved": moved}


def label_dataset(root: str | Path, cfg: PseudoLabelConfig | None = None, log: Callable[[str], None] = print,
                  viz: int = 0) -> dict[str, Any]:
    """Pseudo-label every video of ``cfg.splits`` (paper section "Instance Segmentation").

    Writes ``labels/pseudo_<split>.json`` (COCO), ``labels/quality_<split>.json``
    where ground-truth masks exist, ``labels/pseudo_label.yaml`` and ``viz``
    figures. Resumable: finished videos are skipped. Returns per split the
    counts (``splits``), quality (``quality``: None without ground-truth
    masks), ``viz`` paths, and timings: ``seconds`` in all, ``flow_seconds``
    in optical flow, ``quality_seconds`` comparing with ground truth, for the
    ``pairs`` frame pairs labelled by this run.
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


# ---------------------------------------------------------------- quality against ground truth


def mask_iou(a: list[np.ndarray], b: list[np.ndarray]) -> np.ndarray:
    """IoU matrix (len(a), len(b)) of bool masks of one size."""
    if not a or not b:
        return np.zeros((len(a), len(b)))
    fa = np.stack([m.ravel() for m in a]).astype(np.float32)
    fb = np.stack([m.ravel() for m in b]).astype(np.float32)
    inter = fa @ fb.T
    union = fa.sum(1)[:, None] + fb.sum(1)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def match_masks(pseudo: list[np.ndarray], gt: list[np.ndarray], min_iou: float = MATCH_IOU) -> list[tuple[int, int, float]]:
    """One-to-one matches (pseudo index, gt index, IoU) with IoU >= ``min_iou``, maximising total IoU."""
    iou = mask_iou(pseudo, gt)
    if iou.size == 0:
        return []
    rows, cols = linear_sum_assignment(-iou)
    return [(int(r), int(c), float(iou[r, c])) for r, c in zip(rows, cols) if iou[r, c] >= min_iou]


def rotation_degrees(q1: list[float], q2: list[float]) -> float:
    """Angle of the rotation between two unit quaternions [w, x, y, z], in degrees."""
    d = abs(float(np.dot(np.asarray(q1, float), np.asarray(q2, float))))
    return math.degrees(2 * math.acos(min(1.0, d)))


def moved(obj_t: dict[str, Any], obj_t1: dict[str, Any], scale: tuple[float, float], threshold_px: float) -> bool:
    """Did a ground-truth object truly move between t and t+1?

    Yes when its projected centre moved more than ``threshold_px`` at model
    resolution (the same bar the flow must clear) or its orientation changed
    by more than 5 degrees (a block tipping about its centre moves its pixels
    without moving its centre).
    """
    dx = (obj_t1["center"][0] - obj_t["center"][0]) * scale[0]
    dy = (obj_t1["center"][1] - obj_t["center"][1]) * scale[1]
    if math.hypot(dx, dy) > threshold_px:
        return True
    q1, q2 = obj_t.get("quaternion"), obj_t1.get("quaternion")
    return q1 is not None and q2 is not None and rotation_degrees(q1, q2) > MOVED_DEGREES


@dataclass
class QualityTally:
    """Running counts of :func:`tally_frame`; :func:`quality_numbers` turns them into rates."""

    frames: int = 0
    videos: int = 0
    pseudo: int = 0
    gt: int = 0
    matched: int = 0
    iou_sum: float = 0.0
    gt_moved: int = 0
    matched_moved: int = 0
    iou_sum_moved: float = 0.0
    group_hits: int = 0
    bound_pseudo: int = 0
    bound_matched_moved: int = 0


def is_moving_group(pseudo: np.ndarray, gt: list[np.ndarray], is_moved: list[bool], min_iou: float = MATCH_IOU) -> bool:
    """Is a pseudo mask the mask of one moving object or of touching objects that all move?

    The rule cannot split objects that move together (a falling pair of
    blocks is one connected moving region), so this credits a mask whose IoU
    with the union of the objects it mostly covers (more than half of each
    one's pixels) is >= ``min_iou``, when all of those objects moved.
    """
    covered = [k for k, g in enumerate(gt) if g.any() and (pseudo & g).sum() > 0.5 * g.sum()]
    if not covered or not all(is_moved[k] for k in covered):
        return False
    union = np.logical_or.reduce([gt[k] for k in covered])
    return (pseudo & union).sum() / (pseudo | union).sum() >= min_iou


def perfect_motion_masks(gt: list[np.ndarray], is_moved: list[bool], cfg: PseudoLabelConfig,
                         frame: np.ndarray | None = None) -> list[np.ndarray]:
    """The rule applied to perfect motion: the moving pixels are the visible pixels of the objects that moved.

    ``gt`` holds the visible masks of frame t (at least one) at the stored
    resolution, ``frame`` frame t (stored resolution; needed by ``--split
    motion``, whose colour cue reads it; its affine cue has only this
    constant flow, so there its bound is the paper rule's).
    Their components, minimum area and hulls at model resolution, as the
    rule treats flow. These are the masks exactly right flow would give, a
    ceiling in practice (not a strict bound: a flow error can split a moving
    group by luck): the gap to the flow-based masks is the flow's, what
    remains is the rule's (touching objects that move together).
    """
    h, w = gt[0].shape
    moving = np.zeros((cfg.size, cfg.size), bool)
    for g, m in zip(gt, is_moved):
        if m:
            moving |= cv2.resize(g.astype(np.uint8), (cfg.size, cfg.size), interpolation=cv2.INTER_NEAREST) > 0
    flow = np.zeros((cfg.size, cfg.size, 2), np.float32)
    flow[moving, 0] = 2 * cfg.threshold_px + 1
    if cfg.split == "none" or frame is None:
        hulls = hulls_from_flow(flow, cfg.threshold_px, cfg.min_area_px, cfg.connectivity)
    else:
        hulls = frame_hulls(flow, resize_frame(frame, cfg.size), cfg)
    return [rasterize_hull(hull, h, w, (w / cfg.size, h / cfg.size)) for hull in hulls]


def tally_frame(tally: QualityTally, pseudo: list[np.ndarray], objs_t: list[dict], objs_t1: list[dict],
                cfg: PseudoLabelConfig, width: int, height: int, frame: np.ndarray | None = None) -> None:
    """Add one frame's matches to the tally: the pseudo masks of frame t, and the rule on perfect motion.

    ``objs_t``/``objs_t1`` are the ground-truth entries of frames t and t+1
    (``gt.json``), ``width``/``height`` the stored frame size of the masks,
    ``frame`` frame t as stored (for the bound of ``--split motion``).
    """
    by_id = {o["id"]: o for o in objs_t1}
    visible = [o for o in objs_t if o["visible"]]
    gt = [store.decode_mask(o["mask"]) for o in visible]
    scale = (cfg.size / width, cfg.size / height)
    is_moved = [o["id"] in by_id and moved(o, by_id[o["id"]], scale, cfg.threshold_px) for o in visible]
    tally.frames += 1
    tally.pseudo += len(pseudo)
    tally.gt += len(gt)
    tally.gt_moved += sum(is_moved)
    matches = match_masks(pseudo, gt)
    tally.matched += len(matches)
    tally.iou_sum += sum(iou for _, _, iou in matches)
    for _, g, iou in matches:
        if is_moved[g]:
            tally.matched_moved += 1
            tally.iou_sum_moved += iou
    tally.group_hits += sum(is_moving_group(p, gt, is_moved) for p in pseudo)
    if any(is_moved):
        bound = perfect_motion_masks(gt, is_moved, cfg, frame)
        tally.bound_pseudo += len(bound)
        tally.bound_matched_moved += sum(is_moved[g] for _, g, _ in match_masks(bound, gt))


def _ratio(a: float, b: float) -> float | None:
    return a / b if b else None


QUALITY_DEFINITION = (
    "Per frame t, pseudo masks are matched one-to-one to the visible ground-truth masks of frame t (Hungarian "
    "assignment on mask IoU at the stored resolution; a match needs IoU >= 0.5). precision = matched pseudo masks / "
    "all pseudo masks; recall = matched GT objects / visible GT objects; mean_iou over matches. An object 'moved' "
    "between t and t+1 if its projected centre moved more than threshold*size px at model resolution or its "
    "orientation changed more than 5 degrees; moved.precision = pseudo masks matched to a moved object / all pseudo "
    "masks, moved.recall = matched moved objects / moved objects. moved.group_precision also credits a mask with "
    "IoU >= 0.5 against the union of the objects it mostly covers when all of them moved (the rule gives one mask "
    "to touching objects that move together). perfect_motion: the same rule (components, min_area, hulls at model "
    "resolution) run on the ground-truth masks of the moved objects instead of thresholded flow; its moved "
    "precision/recall are what exactly right flow would reach with this rule (a ceiling in practice).")


def quality_numbers(t: QualityTally) -> dict[str, Any]:
    """Precision, recall and mean IoU of the matches, overall, for objects that moved, and the rule's bound."""
    return {
        "videos": t.videos, "frames": t.frames, "pseudo_masks": t.pseudo, "gt_objects": t.gt, "matched": t.matched,
        "precision": _ratio(t.matched, t.pseudo), "recall": _ratio(t.matched, t.gt),
        "mean_iou": _ratio(t.iou_sum, t.matched),
        "moved": {"gt_objects": t.gt_moved, "matched": t.matched_moved,
                  "precision": _ratio(t.matched_moved, t.pseudo), "recall": _ratio(t.matched_moved, t.gt_moved),
                  "mean_iou": _ratio(t.iou_sum_moved, t.matched_moved),
                  "group_precision": _ratio(t.group_hits, t.pseudo)},
        "perfect_motion": {"pseudo_masks": t.bound_pseudo, "matched_moved": t.bound_matched_moved,
                           "precision": _ratio(t.bound_matched_moved, t.bound_pseudo),
                           "recall": _ratio(t.bound_matched_moved, t.gt_moved)},
        "iou_threshold": MATCH_IOU,
        "definition": QUALITY_DEFINITION,
    }


def split_quality(st: store.Store, partials: list[dict[str, Any]], cfg: PseudoLabelConfig, split: str,
                  log: Callable[[str], None] = print) -> dict[str, Any] | None:
    """Agreement of one split's pseudo masks with the ground-truth masks; None where there are none.

    With ``--split motion`` the paper's rule on the same flow is scored too,
    under ``paper_rule``, so that one run shows what splitting gained.
    """
    tally, paper = QualityTally(), QualityTally()
    paper_cfg = dataclasses.replace(cfg, split="none")
    no_masks = 0
    for part in partials:
        gt = st.ground_truth(part["video"])
        if gt is None:
            continue
        if any(o.get("mask") is None for fr in gt["frames"] for o in fr if o["visible"]):
            no_masks += 1  # CVP-style ground truth: centres and fixed boxes, no masks
            continue
        tally.videos += 1
        paper.videos += 1
        w, h = part["width"], part["height"]
        scale = (w / cfg.size, h / cfg.size)
        for fr in part["frames"]:
            t = fr["frame"]
            objs_t, objs_t1 = gt["frames"][t], gt["frames"][t + cfg.gap]
            pseudo = [store.decode_mask(a["segmentation"]) for a in fr["annotations"]]
            frame = st.read_frame(part["video"], t) if cfg.split != "none" else None
            tally_frame(tally, pseudo, objs_t, objs_t1, cfg, w, h, frame)
            if "paper_hulls" in fr:
                masks = [rasterize_hull(np.asarray(q, np.int32), h, w, scale) for q in fr["paper_hulls"]]
                tally_frame(paper, [m for m in masks if m.any()], objs_t, objs_t1, paper_cfg, w, h)
    if no_masks:
        log(f"{split}: {no_masks} video(s) have ground truth without masks (CVP-style); their quality is skipped")
    if tally.videos == 0:
        return None
    out = {"split": split, "rule": cfg.split, **quality_numbers(tally)}
    if paper.frames:
        out["paper_rule"] = {"split": split, "rule": "none", **quality_numbers(paper)}
    return out


def format_quality(quality: dict[str, Any]) -> str:
    """A table of quality numbers: one split's dict (``quality_<split>.json``) or {split: dict or None}."""
    if "precision" in quality:
        quality = {quality.get("split", "all"): quality}

    def f(x: float | None) -> str:
        return "-" if x is None else f"{x:.3f}"

    rows: list[tuple[str, dict | None]] = []
    for split, q in quality.items():
        if q is not None and "paper_rule" in q:  # --split motion: both rules on the same flow
            rows += [(f"{split} ({q['rule']})", q), (f"{split} (none)", q["paper_rule"])]
        else:
            rows.append((split, q))
    w = max([6] + [len(name) for name, _ in rows])
    lines = [
        "pseudo masks vs ground truth, matched one-to-one at IoU >= 0.5 (moved: objects that moved t -> t+1;",
        "group: also credits one mask over touching objects that all moved; bound: the rule on perfect motion;",
        "(motion): touching movers split, (none): the paper's rule on the same flow)",
        f"{'':{w}} {'':>6} {'':>6} {'':>5} {'all objects':^20}   {'moved objects':^38}   {'bound':^13}",
        f"{'split':<{w}} {'frames':>6} {'pseudo':>6} {'GT':>5} {'prec':>6} {'recall':>6} {'mIoU':>6}   "
        f"{'GT':>5} {'prec':>6} {'recall':>6} {'mIoU':>6} {'group':>6}   {'prec':>6} {'recall':>6}",
    ]
    for split, q in rows:
        if q is None:
            lines.append(f"{split:<{w}} (no videos with ground-truth masks)")
            continue
        m, b = q["moved"], q["perfect_motion"]
        lines.append(
            f"{split:<{w}} {q['frames']:>6} {q['pseudo_masks']:>6} {q['gt_objects']:>5} {f(q['precision']):>6} "
            f"{f(q['recall']):>6} {f(q['mean_iou']):>6}   {m['gt_objects']:>5} {f(m['precision']):>6} "
            f"{f(m['recall']):>6} {f(m['mean_iou']):>6} {f(m['group_precision']):>6}   {f(b['precision']):>6} "
            f"{f(b['recall']):>6}")
    return "\n".join(lines)


# ---------------------------------------------------------------- figures (paper Fig. 4)


PALETTE = np.array([[255, 255, 255], [255, 150, 40], [64, 200, 255], [255, 90, 255], [120, 255, 90], [255, 220, 0]],
                   np.uint8)


def _panel(img: np.ndarray, title: str, scale: int) -> np.ndarray:
    img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    head = np.full((18, img.shape[1], 3), 255, np.uint8)
    cv2.putText(head, title, (3, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([head, img], axis=0)


def render_figure(frame_t: np.ndarray, frame_t1: np.ndarray, flow: np.ndarray, masks: list[np.ndarray],
                  threshold_px: float, flow_title: str = "flow") -> np.ndarray:
    """frame t | frame t+1 | flow magnitude (threshold outlined) | pseudo masks on frame t, as one RGB image."""
    h, w = frame_t.shape[:2]
    scale = max(1, round(224 / max(h, w)))  # small datasets (64 px) are enlarged so the figure is legible
    mag = np.hypot(flow[..., 0], flow[..., 1])
    top = max(float(mag.max()), 3 * threshold_px)
    colour = cv2.applyColorMap(np.clip(mag / top * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    colour = cv2.cvtColor(colour, cv2.COLOR_BGR2RGB)
    edge = (mag > threshold_px).astype(np.uint8)
    contours, _ = cv2.findContours(edge, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(colour, contours, -1, (255, 255, 255), 1)
    colour = cv2.resize(colour, (w, h), interpolation=cv2.INTER_NEAREST)
    # Objects are pure colours, so a tint would hide them: dim what is outside the masks, outline each mask.
    inside = np.logical_or.reduce(masks) if masks else np.zeros((h, w), bool)
    overlay = np.where(inside[..., None], frame_t, (0.35 * frame_t).astype(np.uint8))
    for k, m in enumerate(masks):
        cs, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(overlay, cs, -1, tuple(int(c) for c in PALETTE[k % len(PALETTE)]), 1)
    panels = [_panel(frame_t, "frame t", scale), _panel(frame_t1, "frame t+1", scale),
              _panel(colour, f"{flow_title} |v| (max {mag.max():.1f} px)", scale),
              _panel(overlay, f"{len(masks)} pseudo mask(s)", scale)]
    gap = np.full((panels[0].shape[0], 4, 3), 255, np.uint8)
    out = panels[0]
    for p in panels[1:]:
        out = np.concatenate([out, gap, p], axis=1)
    return out


def _viz_choices(all_partials: dict[str, list[dict[str, Any]]], n: int) -> list[tuple[str, dict, dict]]:
    """Up to ``n`` frames with at least one pseudo mask, spread over videos (round robin, middle frames first)."""
    queues = []
    for split, partials in all_partials.items():
        for part in partials:
            frames = [fr for fr in part["frames"] if fr["annotations"]]
            mid = len(part["frames"]) / 2
            frames.sort(key=lambda fr: (abs(fr["frame"] - mid), fr["frame"]))
            if frames:
                queues.append((split, part, frames))
    out: list[tuple[str, dict, dict]] = []
    depth = 0
    while len(out) < n and any(depth < len(q[2]) for q in queues):
        for split, part, frames in queues:
            if depth < len(frames) and len(out) < n:
                out.append((split, part, frames[depth]))
        depth += 1
    return out


def write_viz(st: store.Store, all_partials: dict[str, list[dict[str, Any]]], cfg: PseudoLabelConfig, n: int,
              get_flow: Callable[[], FlowFn]) -> list[Path]:
    """``n`` figures like the paper's Fig. 4 in ``labels/viz/``; flow is recomputed for the chosen frames."""
    out_dir = st.labels_dir() / "viz"
    for old in out_dir.glob("*.png") if out_dir.is_dir() else []:
        old.unlink()  # figures of an earlier run may show other settings
    paths = []
    for split, part, fr in _viz_choices(all_partials, n):
        name, t = part["video"], fr["frame"]
        a, b = st.read_frame(name, t), st.read_frame(name, t + cfg.gap)
        flow, compensated = object_flow(flow_at_model_size(a, b, cfg, get_flow()), cfg)
        masks = [store.decode_mask(ann["segmentation"]) for ann in fr["annotations"]]
        fig = render_figure(a, b, flow, masks, cfg.threshold_px, "flow less the camera's" if compensated else "flow")
        paths.append(atomic_write_bytes(out_dir / f"{split}-{name}-{t:05d}.png", encode_png(fig)))
    return paths
