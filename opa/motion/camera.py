"""The camera's own motion: a global homography of the background, fitted to optical flow.

With a moving camera every background pixel moves, so neither the paper's flow threshold
(pseudo labels) nor G's copied background I_back (Eq. 7) holds. Both take the background's
motion out first: H (3 x 3, pixel centres at integer coordinates, frame a -> frame b) is fitted
by RANSAC (OpenCV's ``findHomography`` or ``estimateAffinePartial2D``) to the flow of the
pixels no object covers, so a moving object is an outlier rather than part of the fit.

* pseudo labels threshold the flow *minus* the motion H induces (:func:`residual_flow`);
* the model, from two context frames, extrapolates H over the horizon (H^k at step k,
  :func:`extrapolate`) and moves the frame G copies from and the entities' boxes in it
  (:func:`warp_image`, :func:`warp_boxes`).
"""
from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from opa.motion.flow import FlowFn, dis_flow

Model = Literal["affine", "homography"]
MIN_POINTS = 16  # fewer background samples than this and no motion is fitted (H = identity)


def fit_motion(flow: np.ndarray, keep: np.ndarray | None = None, model: Model = "homography",
               stride: int = 2, tolerance: float = 1.0) -> np.ndarray:
    """H (3, 3, float64) mapping frame a's pixels to frame b's, from the forward flow (H, W, 2) of the
    pixels ``keep`` (H, W bool; default all) sampled every ``stride`` px, by RANSAC with ``tolerance``
    px; affine: rotation, uniform scale and shift only. Identity where too few pixels or no fit."""
    h, w = flow.shape[:2]
    ys, xs = np.mgrid[0:h:stride, 0:w:stride]
    if keep is not None:
        sel = keep[ys, xs]
        ys, xs = ys[sel], xs[sel]
    src = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)
    if len(src) < MIN_POINTS:
        return np.eye(3)
    dst = src + flow[src[:, 1].astype(int), src[:, 0].astype(int)].astype(np.float32)
    if model == "homography":
        hom, _ = cv2.findHomography(src, dst, cv2.RANSAC, tolerance)
        if hom is not None and abs(hom[2, 2]) > 1e-9 and _plausible(hom / hom[2, 2], h, w):
            return hom / hom[2, 2]
        # A degenerate sample (the background's pixels along a line, say): the 4-parameter fit instead.
    a, _ = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=tolerance)
    aff = None if a is None else np.vstack([a, [0.0, 0.0, 1.0]])
    return aff if aff is not None and _plausible(aff, h, w) else np.eye(3)


def _plausible(hom: np.ndarray, height: int, width: int) -> bool:
    """A camera's motion between two nearby frames: finite, invertible, scaling by at most 2 x either way,
    and no image corner moved by more than a quarter of the image."""
    if not np.isfinite(hom).all():
        return False
    det = float(np.linalg.det(hom[:2, :2]))
    return 0.25 <= det <= 4.0 and corner_shift(hom, height, width) <= max(height, width) / 4


_FLOW: FlowFn | None = None


def fit_frames(before: torch.Tensor, after: torch.Tensor, keep: torch.Tensor, model: Model = "homography"
               ) -> torch.Tensor:
    """H (B, 3, 3, float32) from ``before`` to ``after`` (B, 3, H, W in [0, 1]): :func:`fit_motion` on their
    DIS flow (opa.motion.flow's fine preset) at the pixels ``keep`` (B, H, W bool)."""
    global _FLOW
    if _FLOW is None:
        _FLOW = dis_flow("fine")

    def u8(x: torch.Tensor) -> np.ndarray:
        return (x.detach().float().clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255).round().astype(np.uint8)
    homs = [fit_motion(_FLOW(u8(a), u8(b)), k.cpu().numpy(), model) for a, b, k in zip(before, after, keep)]
    return torch.tensor(np.stack(homs), dtype=torch.float32)


def motion_field(hom: np.ndarray, height: int, width: int) -> np.ndarray:
    """The flow (H, W, 2) float32 that ``hom`` induces: where each pixel centre moves."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    p = np.stack([xs, ys, np.ones_like(xs)], -1) @ hom.T
    return (p[..., :2] / p[..., 2:] - np.stack([xs, ys], -1)).astype(np.float32)


def corner_shift(hom: np.ndarray, height: int, width: int) -> float:
    """How far (px) ``hom`` moves the farthest of the image's four corners: its size as one number."""
    c = np.array([[0, 0, 1], [width - 1, 0, 1], [0, height - 1, 1], [width - 1, height - 1, 1]], float)
    p = c @ hom.T
    return float(np.linalg.norm(p[:, :2] / p[:, 2:] - c[:, :2], axis=1).max())


def residual_flow(flow: np.ndarray, hom: np.ndarray) -> np.ndarray:
    """``flow`` with the camera's motion ``hom`` taken out: what moved in the world."""
    return flow - motion_field(hom, *flow.shape[:2])


def extrapolate(hom: torch.Tensor, steps: int) -> list[torch.Tensor]:
    """H^1 .. H^steps of per-image motions (B, 3, 3): the camera keeps moving as it did between the
    context frames (constant velocity in the image, as D's observed velocity is)."""
    hom = hom.float()
    out, cur = [], torch.eye(3, device=hom.device).expand_as(hom)
    with _float32(hom):
        for _ in range(steps):
            cur = hom @ cur
            out.append(cur)
    return out


def _float32(x: torch.Tensor) -> torch.autocast:
    # Coordinates of 60-110 px on bfloat16's grid are 0.5 px apart: these products stay float32 under autocast.
    return torch.autocast(x.device.type, enabled=False)


def warp_image(image: torch.Tensor, hom: torch.Tensor) -> torch.Tensor:
    """``image`` (B, C, H, W) as the camera moved by ``hom`` (B, 3, 3) sees it: each output pixel
    sampled (bilinear) where H^-1 takes it; what came into view from outside repeats the border."""
    b, _, h, w = image.shape
    with _float32(image):
        hom = hom.float().to(image.device)
        ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32, device=image.device),
                                torch.arange(w, dtype=torch.float32, device=image.device), indexing="ij")
        pts = torch.stack([xs, ys, torch.ones_like(xs)], -1).reshape(1, -1, 3)
        src = pts @ torch.linalg.inv(hom).transpose(1, 2)
        src = src[..., :2] / src[..., 2:]
        scale = torch.tensor([w, h], dtype=torch.float32, device=image.device)
        grid = ((2 * src + 1) / scale - 1).reshape(b, h, w, 2)
        return F.grid_sample(image.float(), grid, mode="bilinear", padding_mode="border",
                             align_corners=False).to(image.dtype)


def warp_boxes(boxes: torch.Tensor, hom: torch.Tensor, size: int) -> torch.Tensor:
    """Boxes (B, N, 4: cx, cy, w, h as fractions of ``size``) moved by ``hom`` (B, 3, 3): the box
    around their four moved corners."""
    with _float32(boxes):
        # Continuous coordinates (a pixel spans [i, i + 1]) to pixel centres, where H is defined, and back.
        cx, cy, bw, bh = (boxes.float() * size).unbind(-1)
        x0, x1, y0, y1 = cx - bw / 2 - 0.5, cx + bw / 2 - 0.5, cy - bh / 2 - 0.5, cy + bh / 2 - 0.5
        corners = torch.stack([torch.stack([x0, y0], -1), torch.stack([x1, y0], -1),
                               torch.stack([x0, y1], -1), torch.stack([x1, y1], -1)], -2)  # B, N, 4, 2
        p = torch.cat([corners, torch.ones_like(corners[..., :1])], -1) @ hom.float().to(boxes.device)[:, None].transpose(-1, -2)
        p = p[..., :2] / p[..., 2:] + 0.5
        lo, hi = p.min(-2).values, p.max(-2).values
        return (torch.cat([(lo + hi) / 2, hi - lo], -1) / size).to(boxes.dtype)
