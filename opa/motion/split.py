"""Separating objects that move together (``opa pseudo-label --split motion``), beyond the paper.

The paper's rule gives one pseudo mask per connected moving region, so blocks
that touch and fall together become one mask, and a block whose plain
interior gives the flow nothing to follow is found only in part (its moving
edges). Motion says *which* pixels belong to movers; where one mover ends and
the next begins, two cues can tell (``motion_split.cue``):

* ``colour`` (the default): the frame is cut into regions of one
  chromaticity (r, g of normalised RGB: invariant to shading, so the lit and
  shaded faces of one block are one region, while blocks of different colour
  and the floor are not); a region is a mover when at least ``vote`` of its
  interior (eroded by ``erode`` px, away from the flow's smeared boundary)
  moves. Each moving region is a mask: touching movers are separated, and a
  block's still interior is filled in. A moving component that no region
  explains keeps the paper's mask.
* ``affine``: flow alone. Within each moving component, sequential RANSAC
  finds the affine motions (the projection of a rigid motion is close to
  affine) that its pixels follow, pixels go to the motion whose residual,
  averaged over a window, is lowest, and neighbouring parts are merged while
  one motion explains both within the flow's noise (model selection).

Measured on the quickstart's hard-look training videos (30 videos, 450 frame
pairs, flow at 112 px, components >= 200 px; moved objects, IoU >= 0.5):
paper rule precision 0.50 / recall 0.31; ``affine`` lowers precision (DIS
flow inside a plain block is interpolated from its edges, so the residuals
do not follow the objects' outlines); ``colour`` 0.88 / 0.76. Numbers on the
other looks are in docs/results.md. Everything is numpy and OpenCV, at model
resolution.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from opa.config import option


CUES = ("colour", "affine")


@dataclass
class SplitConfig:
    """Settings of ``--split motion`` (``motion_split.<key>=...``); see the module notes for the two cues."""

    cue: Literal["colour", "affine"] = option("colour", "what separates touching movers: colour (regions of one "
                                                        "chromaticity that move) or affine (flow alone)")
    edge: float = option(14.0, "colour: chromaticity change (percent of r, g) that ends a region")
    dark: float = option(3.0, "colour: added to R, G, B before normalising, so that dark pixels' noise "
                              "does not make edges")
    vote: float = option(0.2, "colour: a region moves when this share of its interior moves")
    max_area: float = option(0.25, "colour: a region over this fraction of the image is background (a floor "
                                    "whose noise the flow took for motion), never a mover")
    erode: int = option(2, "colour: px eroded off a region before its vote (the flow smears across outlines)")
    cover: float = option(0.2, "colour: the moving regions must cover this share of their component's moving "
                               "pixels, else (a textured mover, cut into many small regions) the component "
                               "keeps the paper's mask")
    min_part: float = option(0.5, "smallest part kept, as a fraction of min_area")
    tol: float = option(0.5, "affine: flow noise in px; a pixel follows a motion when its flow is within "
                             "max(tol, tol_rel * the component's median flow) of it")
    tol_rel: float = option(0.15, "affine: relative part of the tolerance")
    max_parts: int = option(6, "affine: most motions searched per moving component")
    iterations: int = option(64, "affine: RANSAC samples per motion")
    radius: int = option(6, "affine: px; RANSAC samples three pixels within this distance of each other")
    smooth: int = option(5, "affine: px; side of the window over which residuals are averaged")
    seed: int = option(0, "affine: seed of the RANSAC sampling")

    def __post_init__(self) -> None:
        if self.cue not in CUES:
            raise ValueError(f"motion_split.cue must be one of {list(CUES)}, got {self.cue!r}")
        if self.edge <= 0 or self.dark < 0 or not 0 < self.vote <= 1 or self.erode < 0:
            raise ValueError("motion_split: edge > 0, dark >= 0, 0 < vote <= 1 and erode >= 0 needed, "
                             f"got {self.edge}, {self.dark}, {self.vote}, {self.erode}")
        if not 0 < self.max_area <= 1:
            raise ValueError(f"motion_split.max_area must be in (0, 1], got {self.max_area}")
        if not 0 <= self.cover <= 1:
            raise ValueError(f"motion_split.cover must be in [0, 1], got {self.cover}")
        if self.min_part < 0 or self.tol <= 0 or self.tol_rel < 0:
            raise ValueError(f"motion_split: min_part >= 0, tol > 0 and tol_rel >= 0 needed, got {self.min_part}, "
                             f"{self.tol}, {self.tol_rel}")
        if self.max_parts < 1 or self.iterations < 1 or self.radius < 1 or self.smooth < 1:
            raise ValueError("motion_split.max_parts, iterations, radius and smooth must be >= 1, got "
                             f"{self.max_parts}, {self.iterations}, {self.radius}, {self.smooth}")


# ---------------------------------------------------------------- cue "colour"


def chromaticity_edges(frame: np.ndarray, dark: float) -> np.ndarray:
    """Per pixel, how fast chromaticity (r, g in percent of R + G + B) changes: the largest Sobel gradient / 4."""
    f = frame.astype(np.float32) + dark
    rg = 100 * f[..., :2] / f.sum(axis=2, keepdims=True)
    gx = cv2.Sobel(rg, cv2.CV_32F, 1, 0, ksize=3) / 4
    gy = cv2.Sobel(rg, cv2.CV_32F, 0, 1, ksize=3) / 4
    return np.sqrt((gx ** 2 + gy ** 2).sum(axis=2))


def colour_regions(frame: np.ndarray, edge: float, dark: float) -> np.ndarray:
    """Regions of one chromaticity: int labels (0 on edge pixels), 4-connected pixels with gradient <= ``edge``."""
    _, labels = cv2.connectedComponents((chromaticity_edges(frame, dark) <= edge).astype(np.uint8), connectivity=4)
    return labels


def moving_regions(component: np.ndarray, moving: np.ndarray, regions: np.ndarray, cfg: SplitConfig,
                   min_part: float) -> list[tuple[int, np.ndarray]]:
    """(region id, mask) of the regions under a moving component that move; masks grown 1 px over their edges."""
    out = []
    kernel = np.ones((2 * cfg.erode + 1,) * 2, np.uint8)
    for i in np.unique(regions[component]):
        if i == 0:
            continue
        r = regions == i
        if r.sum() > cfg.max_area * r.size:
            continue
        inner = cv2.erode(r.astype(np.uint8), kernel).astype(bool) if cfg.erode else r
        if inner.sum() < 10:  # a thin region has no interior to vote with: its own pixels vote
            inner = r
        if (inner & moving).sum() < cfg.vote * inner.sum():
            continue
        grown = cv2.dilate(r.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        if grown.sum() >= min_part:
            out.append((int(i), grown))
    return out


# ---------------------------------------------------------------- cue "affine"


def _design(xy: np.ndarray) -> np.ndarray:
    return np.concatenate([xy, np.ones((len(xy), 1))], axis=1)


def fit_affine(xy: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Least-squares affine motion A (3, 2) with flow ~ [x, y, 1] @ A."""
    a, *_ = np.linalg.lstsq(_design(xy), flow, rcond=None)
    return a


def residual(a: np.ndarray, xy: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Per pixel, the distance in px between its flow and motion ``a``'s."""
    return np.linalg.norm(_design(xy) @ a - flow, axis=1)


def ransac_affine(xy: np.ndarray, flow: np.ndarray, tol: float, iterations: int, radius: float,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The affine motion most of these pixels follow: (A, inlier bool mask), refit on its inliers.

    Each sample is a pixel and two others within ``radius`` of it, so that a
    sample tends to lie on one object.
    """
    n = len(xy)
    best, best_count = None, -1
    for _ in range(iterations):
        i = rng.integers(n)
        near = np.flatnonzero(np.abs(xy - xy[i]).max(axis=1) <= radius)
        if len(near) < 3:
            continue
        idx = np.concatenate([[i], rng.choice(near[near != i], 2, replace=False)])
        a = fit_affine(xy[idx], flow[idx])
        count = int((residual(a, xy, flow) <= tol).sum())
        if count > best_count:
            best, best_count = a, count
    if best is None:  # too few pixels near each other: one motion for all
        best = fit_affine(xy, flow)
    inliers = residual(best, xy, flow) <= tol
    if inliers.sum() >= 3:
        best = fit_affine(xy[inliers], flow[inliers])
        inliers = residual(best, xy, flow) <= tol
    return best, inliers


def assign(models: list[np.ndarray], mask: np.ndarray, flow: np.ndarray, smooth: int) -> np.ndarray:
    """Label image (int, -1 outside ``mask``): each pixel's motion, by residual averaged over a window."""
    h, w = mask.shape
    ys, xs = np.mgrid[0:h, 0:w]
    xy = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    costs = []
    m = mask.astype(np.float32)
    norm = cv2.blur(m, (smooth, smooth)) + 1e-6
    for a in models:
        r = residual(a, xy, flow.reshape(-1, 2)).reshape(h, w).astype(np.float32)
        costs.append(cv2.blur(r * m, (smooth, smooth)) / norm)  # the window's mean over component pixels only
    labels = np.argmin(np.stack(costs), axis=0)
    return np.where(mask, labels, -1)


def _touching(a: np.ndarray, b: np.ndarray) -> bool:
    return bool((cv2.dilate(a.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)[b].any())


def merge_parts(parts: list[np.ndarray], flow: np.ndarray, tol: float, min_area: float) -> list[np.ndarray]:
    """Merge touching parts that one affine motion explains within ``tol``, and parts under ``min_area``.

    Model selection: a split survives only where the joint fit leaves one of
    the two parts with a median residual above the flow's noise. Pairs that
    fit best are merged first.
    """
    h, w = flow.shape[:2]
    parts = [p for p in parts if p.any()]

    def cost(p: np.ndarray, q: np.ndarray) -> float:
        u = p | q
        ys, xs = np.nonzero(u)
        xy = np.stack([xs, ys], 1).astype(np.float64)
        f = flow[ys, xs].astype(np.float64)
        r = residual(fit_affine(xy, f), xy, f)
        return max(float(np.median(r[p[ys, xs]])), float(np.median(r[q[ys, xs]])))

    while len(parts) > 1:
        small = [k for k, p in enumerate(parts) if p.sum() < min_area]
        pairs = [(cost(parts[i], parts[j]), i, j) for i in range(len(parts)) for j in range(i + 1, len(parts))
                 if _touching(parts[i], parts[j])]
        if small:  # a part too small to be an object joins its best-fitting neighbour, whatever its cost
            k = min(small, key=lambda k: parts[k].sum())
            cand = [(c, i, j) for c, i, j in pairs if k in (i, j)]
            if not cand:
                parts.pop(k)  # isolated fragment (possible after assignment): dropped, like a small component
                continue
            _, i, j = min(cand)
        else:
            fits = [(c, i, j) for c, i, j in pairs if c <= tol]
            if not fits:
                break
            _, i, j = min(fits)
        parts[i] = parts[i] | parts[j]
        parts.pop(j)
    return [p for p in parts if p.sum() >= min_area]


def affine_parts(component: np.ndarray, flow: np.ndarray, cfg: SplitConfig, min_area: float,
                 rng: np.random.Generator) -> list[np.ndarray]:
    """The parts (bool masks) of one moving component that follow different affine motions."""
    if component.sum() < 2 * min_area:
        return [component]
    ys, xs = np.nonzero(component)
    xy = np.stack([xs, ys], 1).astype(np.float64)
    f = flow[ys, xs].astype(np.float64)
    tol = max(cfg.tol, cfg.tol_rel * float(np.median(np.linalg.norm(f, axis=1))))
    models, left = [], np.ones(len(xy), bool)
    while len(models) < cfg.max_parts and left.sum() >= min_area:
        a, inl = ransac_affine(xy[left], f[left], tol, cfg.iterations, cfg.radius, rng)
        if inl.sum() < min_area and models:
            break
        models.append(a)
        left[np.flatnonzero(left)[inl]] = False
    if len(models) == 1:
        return [component]
    labels = assign(models, component, flow, cfg.smooth)
    parts = []
    for k in range(len(models)):  # a motion's pixels may lie in several places: each is a part
        n, cc = cv2.connectedComponents((labels == k).astype(np.uint8), connectivity=8)
        parts.extend(cc == i for i in range(1, n))
    return merge_parts(parts, flow, tol, min_area) or [component]


# ---------------------------------------------------------------- both


def split_moving(moving: np.ndarray, flow: np.ndarray, frame: np.ndarray, cfg: SplitConfig, min_area: float,
                 connectivity: int = 8) -> list[np.ndarray]:
    """Masks (bool, the flow's size) of the movers in one frame: the paper's components of at least
    ``min_area`` px, each split by ``cfg.cue``.

    ``moving`` is the thresholded flow (bool), ``frame`` frame t (RGB uint8)
    at the flow's size. A region under two components is one mask. Seeded per
    call, so a frame's masks do not depend on the frames labelled before it.
    """
    rng = np.random.default_rng(cfg.seed)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(moving.astype(np.uint8), connectivity=connectivity)
    regions = colour_regions(frame, cfg.edge, cfg.dark) if cfg.cue == "colour" else None
    out, seen = [], set()
    for i in range(1, n):
        if stats[i, cv2.CC_STAT_AREA] < min_area:
            continue
        component = labels == i
        if regions is None:
            out.extend(affine_parts(component, flow, cfg, cfg.min_part * min_area, rng))
            continue
        found = moving_regions(component, moving, regions, cfg, cfg.min_part * min_area)
        covered = np.logical_or.reduce([m for _, m in found] + [np.zeros_like(component)]) & component
        if covered.sum() < cfg.cover * component.sum():  # regions do not explain it (a textured mover)
            out.append(component)
            continue
        out.extend(m for k, m in found if k not in seen)
        seen.update(k for k, _ in found)
    return out
