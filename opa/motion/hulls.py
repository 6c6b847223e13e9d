"""The paper's pseudo-labelling rule as pure functions: flow -> moving components -> convex hulls -> masks.

A frame pair's flow is computed at model size (``flow_at_model_size``) and, as
the config says, has the camera's motion taken out (``object_flow``); its
moving pixels become components and their convex hulls (``hulls_from_flow``,
or movers split apart by ``frame_hulls``), those that are background dropped
(``drop_background``), rasterised at any resolution (``rasterize_hull``);
``moving_hulls`` runs the rule from flow to hulls on one frame pair.
Settings are a ``PseudoLabelConfig`` (opa.motion.pseudo_labels).
"""
from __future__ import annotations

from dataclasses import dataclass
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


def camera_motion(flow: np.ndarray, cfg: PseudoLabelConfig) -> np.ndarray | None:
    """The camera's motion H (3, 3) fitted to a frame pair's flow (opa.motion.camera); None with ``camera: still``,
    where the flow is taken to be the objects' motion alone."""
    return None if cfg.camera == "still" else camera.fit_motion(flow)


def object_flow(flow: np.ndarray, cfg: PseudoLabelConfig, hom: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
    """``flow`` less the camera's motion as ``cfg.camera`` says, and whether any was taken out.

    ``hom``: the camera's motion when :func:`camera_motion` has fitted it already (else it is fitted here).
    """
    if cfg.camera == "still":
        return flow, False
    hom = camera.fit_motion(flow) if hom is None else hom
    if cfg.camera == "auto" and camera.corner_shift(hom, *flow.shape[:2]) <= cfg.threshold_px:
        return flow, False
    return camera.residual_flow(flow, hom), True


BACKGROUND_LIMITS = ("max_area", "camera_tol")  # the config's limits that tell background from objects


def moves_with_camera(mask: np.ndarray, flow: np.ndarray, cam: np.ndarray, tol: float) -> bool:
    """Does the region ``mask`` move as the camera does: its flow within ``tol`` px of the camera's (medians over
    its pixels), where the camera moves it by more than ``tol``?

    ``flow`` is the flow as measured, ``cam`` the camera's motion field (:func:`camera.motion_field`). Under a
    camera that barely moves there every still pixel "moves as the camera", a plain block's interior too (its
    flow is zero while its edges move): there the camera says nothing, and the region stays.
    """
    c = cam[mask]
    if float(np.median(np.linalg.norm(c, axis=1))) <= tol:
        return False
    return float(np.median(np.linalg.norm(flow[mask] - c, axis=1))) < tol


def drop_background(hulls: list[np.ndarray], flow: np.ndarray, hom: np.ndarray | None, cfg: PseudoLabelConfig
                    ) -> tuple[list[np.ndarray], dict[str, int]]:
    """The hulls that are objects, and how many each of :data:`BACKGROUND_LIMITS` took for background.

    A hull covering more than ``cfg.max_area`` of the frame is background (a camera pan or a lighting change
    moves most of the image; no object does); one whose pixels move as the camera's motion ``hom`` does
    (:func:`moves_with_camera`, ``cfg.camera_tol``; skipped without ``hom``) is too, also in frame pairs whose
    flow ``camera: auto`` left as it was. ``flow`` is the flow as measured, camera's motion included, at the
    hulls' size. Each dropped hull is counted once, under the first limit that took it.
    """
    h, w = flow.shape[:2]
    dropped = dict.fromkeys(BACKGROUND_LIMITS, 0)
    cam = camera.motion_field(hom, h, w) if hom is not None and cfg.camera_tol > 0 else None
    kept = []
    for hull in hulls:
        mask = rasterize_hull(hull, h, w)
        if mask.sum() > cfg.max_area * h * w:
            dropped["max_area"] += 1
        elif cam is not None and mask.any() and moves_with_camera(mask, flow, cam, cfg.camera_tol):
            dropped["camera_tol"] += 1
        else:
            kept.append(hull)
    return kept, dropped


@dataclass
class MovingHulls:
    """What moves between a frame pair by the labels' rule: the hulls kept, and what made them."""

    hulls: list[np.ndarray]  # convex hulls (N, 2) in the frame's pixels, background dropped
    dropped: dict[str, int]  # hulls taken for background, per limit of BACKGROUND_LIMITS
    flow: np.ndarray  # the flow the hulls were found in: the camera's motion taken out where it was
    camera: np.ndarray | None  # the camera's motion H (3, 3) fitted to the flow as measured; None with camera: still
    compensated: bool  # whether the camera's motion was taken out


def moving_hulls(flow: np.ndarray, frame: np.ndarray, cfg: PseudoLabelConfig) -> MovingHulls:
    """The pseudo labels' rule on one frame pair's ``flow`` (as measured, on ``frame``'s pixels): the camera's
    motion fitted and taken out (:func:`camera_motion`, :func:`object_flow`), the movers split into hulls
    (:func:`frame_hulls`), and what is background dropped (:func:`drop_background`). The pseudo labels and
    OPA's movers (opa.model.movers) both call this, so the two find moving objects alike."""
    hom = camera_motion(flow, cfg)
    rest, compensated = object_flow(flow, cfg, hom)
    hulls, dropped = drop_background(frame_hulls(rest, frame, cfg), flow, hom, cfg)
    return MovingHulls(hulls, dropped, rest, hom, compensated)
