"""Box geometry shared by D, G and the model: conversions, crops, pastes and the box-to-box warp.

Boxes inside the model are normalised ``(cx, cy, w, h)`` (fractions of the image side,
so one model serves any resolution); the segmenter and the data speak pixel
``(x0, y0, x1, y1)``. Three ways of moving pixels between a box and an image:

- :func:`crop`: the pixels under a box as a P x P patch (RoIAlign), what F corrects.
- :func:`paste`: gamma of the paper's Eq. 4, a P x P patch-space map placed at a box.
- :func:`warp`: the image (or any image-sized map) carried from one box to another by one
  bilinear resampling, exact where the boxes are equal or differ by whole pixels, so a
  moved object is drawn straight from the input frame rather than cropped and pasted.
"""
from __future__ import annotations

from typing import Callable

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torchvision.ops import roi_align


def xyxy_to_cxcywh(boxes: torch.Tensor, size: int | float) -> torch.Tensor:
    """Pixel ``(x0, y0, x1, y1)`` to normalised ``(cx, cy, w, h)``."""
    x0, y0, x1, y1 = boxes.unbind(-1)
    return torch.stack([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0], -1) / size


def cxcywh_to_xyxy(boxes: torch.Tensor, size: int | float) -> torch.Tensor:
    """Normalised ``(cx, cy, w, h)`` to pixel ``(x0, y0, x1, y1)``."""
    cx, cy, w, h = boxes.unbind(-1)
    return torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], -1) * size


def mask_box(mask: np.ndarray) -> list[int]:
    """Tight pixel box ``[x0, y0, x1, y1]`` (x1, y1 exclusive) of a non-empty binary mask (H, W)."""
    x, y, w, h = cv2.boundingRect(np.ascontiguousarray(mask, dtype=np.uint8))
    return [x, y, x + w, y + h]


def on_rows(fn: Callable[..., torch.Tensor], rows: torch.Tensor, *xs: torch.Tensor) -> torch.Tensor:
    """``fn`` (a per-row map, such as a convolution over a batch of patches) applied to the rows ``rows`` (1-D
    indices) of its inputs ``xs`` only; the other rows of the result are zeros. Those rows are what ``fn(*xs)``
    gives (up to the summation order a batch size can change), at the cost of the rows asked for."""
    if rows.numel() == xs[0].shape[0]:
        return fn(*xs)
    if rows.numel() == 0:  # one row for the shape (not every op takes an empty batch), none of it kept
        y = fn(*(x[:1] for x in xs)).detach()
        return y.new_zeros(xs[0].shape[0], *y.shape[1:])
    y = fn(*(x[rows] for x in xs))
    return y.new_zeros(xs[0].shape[0], *y.shape[1:]).index_copy(0, rows, y)


def box_cover(boxes: torch.Tensor, valid: torch.Tensor, size: int, margin: float = 0.0) -> torch.Tensor:
    """(B, S, S) bool: the pixels (centres at integer coordinates) within ``margin`` px of some valid box of
    ``boxes`` (B, N, 4, normalised cxcywh; ``valid`` (B, N) bool) in an S x S image."""
    xyxy = cxcywh_to_xyxy(boxes.float(), size)[..., None, None]  # B, N, 4, 1, 1
    ys = torch.arange(size, dtype=torch.float32, device=boxes.device)[None, None, :, None]
    xs = torch.arange(size, dtype=torch.float32, device=boxes.device)[None, None, None, :]
    inside = ((xs >= xyxy[:, :, 0] - margin) & (xs <= xyxy[:, :, 2] + margin) & (ys >= xyxy[:, :, 1] - margin)
              & (ys <= xyxy[:, :, 3] + margin) & valid[..., None, None])
    return inside.any(1)


def paste(patch: torch.Tensor, boxes: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """gamma (Eq. 4): patch-space maps (M, C, P, P) into (M, C, H, W) images at normalised cxcywh boxes.

    Pixels outside the box are zero. Differentiable in both ``patch`` and ``boxes``.
    """
    m = patch.shape[0]
    h, w = size
    # In float32 even under bf16 autocast: a bfloat16 transform misplaces a small box by ~0.3 px.
    patch = patch.float()
    cx, cy, bw, bh = boxes.float().unbind(-1)
    bw, bh = bw.clamp(min=1e-3), bh.clamp(min=1e-3)
    theta = torch.zeros(m, 2, 3, dtype=torch.float32, device=patch.device)
    # Output coordinate u in [-1, 1] samples the patch at (u - centre) / half-size.
    theta[:, 0, 0] = 1 / bw
    theta[:, 0, 2] = -(2 * cx - 1) / bw
    theta[:, 1, 1] = 1 / bh
    theta[:, 1, 2] = -(2 * cy - 1) / bh
    grid = F.affine_grid(theta, [m, patch.shape[1], h, w], align_corners=False)
    return F.grid_sample(patch, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def crop(image: torch.Tensor, boxes: torch.Tensor, patch: int) -> torch.Tensor:
    """The pixels of ``image`` (B, C, H, W) under normalised cxcywh ``boxes`` (B, N, 4): (B*N, C, P, P)."""
    b, n = boxes.shape[:2]
    h, w = image.shape[-2:]
    cx, cy, bw, bh = boxes.unbind(-1)
    xyxy = torch.stack([(cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h], -1)
    idx = torch.arange(b, device=image.device, dtype=image.dtype)[:, None, None].expand(b, n, 1)
    rois = torch.cat([idx, xyxy.to(image.dtype)], -1).flatten(0, 1)
    return roi_align(image, rois, output_size=patch, spatial_scale=1.0, sampling_ratio=2, aligned=True)


def _tent(src: torch.Tensor, length: int) -> torch.Tensor:
    """Bilinear weights (..., L_out, L_in) of sampling positions ``src`` (..., L_out) in pixel units.

    Position p takes (1 - f) of pixel floor(p) and f of the next, f = p - floor(p): where ``src`` is a
    whole number its row is one-hot (1 and exact zeros), so a whole-pixel shift copies values bit for
    bit, and the weights stay differentiable in ``src`` there too (the one-sided slope, not the zero
    a tent max(0, 1 - |p - j|) has at its peak). Positions beyond the image weigh nothing.
    """
    j = torch.arange(length, device=src.device, dtype=src.dtype)
    j0 = torch.floor(src).detach()
    f = (src - j0)[..., None]
    at = (j == j0[..., None]).to(src.dtype)
    after = (j == j0[..., None] + 1).to(src.dtype)
    return at * (1 - f) + after * f


def warp(source: torch.Tensor, from_boxes: torch.Tensor, to_boxes: torch.Tensor) -> torch.Tensor:
    """Each box's content carried from ``from_boxes`` to ``to_boxes`` by one resampling: (B, N, C, H, W).

    ``source`` (B, C, H, W), one image for all of a row's boxes, or (B, N, C, H, W), one per box;
    boxes (B, N, 4) normalised cxcywh. The whole image moves by the box's affine map (scale
    w_from / w_to, then the centre's shift), not only the box: callers mask the result. Output
    pixel i samples the source at i + d + (i + 0.5 - c_to) (s - 1) along each axis, with d the
    centres' offset and s the scale in pixels: equal boxes give d = 0, s = 1 and the source
    itself, exactly. Axis-aligned, so separable: two small matrix products per box.
    """
    h, w = source.shape[-2:]
    src = source.float()
    fb, tb = from_boxes.float(), to_boxes.float()

    def axis(c_from: torch.Tensor, c_to: torch.Tensor, s_from: torch.Tensor, s_to: torch.Tensor, length: int
             ) -> torch.Tensor:
        i = torch.arange(length, device=src.device, dtype=torch.float32)
        scale = s_from / s_to.clamp(min=1e-3)
        shift = (c_from - c_to) * length
        pos = i + shift[..., None] + (i + 0.5 - c_to[..., None] * length) * (scale[..., None] - 1)
        return _tent(pos, length)  # (B, N, L_out, L_in)

    ry = axis(fb[..., 1], tb[..., 1], fb[..., 3], tb[..., 3], h)
    rx = axis(fb[..., 0], tb[..., 0], fb[..., 2], tb[..., 2], w)
    eq = "bnih,bchw->bnciw" if src.dim() == 4 else "bnih,bnchw->bnciw"
    return torch.einsum("bnciw,bnjw->bncij", torch.einsum(eq, ry, src), rx)
