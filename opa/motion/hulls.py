"""The paper's pseudo-labelling rule as pure functions: flow -> moving components -> convex hulls -> masks.

A frame pair's flow is computed at model size (``flow_at_model_size``) and, as
the config says, has the camera's motion taken out (``object_flow``); its
moving pixels become components and their convex hulls (``hulls_from_flow``,
or movers split apart by ``frame_hulls``), rasterised at any resolution
(``rasterize_hull``). Settings are a ``PseudoLabelConfig`` (opa.motion.pseudo_labels).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from opa.data import store
from opa.data.clips import resize_frame
from opa.motion import camera
from opa.motion.flow import FlowFn
from opa.motion.split import split_moving

if TYPE_CHECKING:
    from opa.motion.pseudo_labels import PseudoLabelConfig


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
