"""Fitting a frame of any aspect ratio to a frame size: crop, pad or stretch.

Real recordings are rarely square (16:9, 2.35:1) while models work on square frames.
``crop`` keeps the centre part of the frame with the target's aspect ratio, ``pad``
keeps the whole frame and adds black bars, ``stretch`` resizes each axis on its own
(the scene squashed: a round object becomes an ellipse). Each is one window of the
source frame, in source pixels, resized to the target; points (ground-truth centres
and boxes) follow the frame through :func:`map_points`.
"""
from __future__ import annotations

from typing import Literal, get_args

import cv2
import numpy as np

FitMode = Literal["crop", "pad", "stretch"]
FIT_MODES: tuple[str, ...] = get_args(FitMode)


def check_mode(how: str) -> None:
    if how not in FIT_MODES:
        raise ValueError(f"fit must be one of {', '.join(FIT_MODES)}, got {how!r}")


def fit_window(src_hw: tuple[int, int], dst_hw: tuple[int, int], how: str) -> tuple[int, int, int, int]:
    """The source window (x0, y0, x1, y1) in source pixels that is resized onto the target.

    crop: the largest centred window with the target's aspect ratio (inside the frame);
    pad: the smallest centred window with it that holds the whole frame (beyond the frame: black);
    stretch: the whole frame.
    """
    check_mode(how)
    h, w = src_hw
    dh, dw = dst_hw
    if how == "stretch" or h * dw == w * dh:
        return 0, 0, w, h
    scale = max(dw / w, dh / h) if how == "crop" else min(dw / w, dh / h)
    ww, wh = int(round(dw / scale)), int(round(dh / scale))
    if how == "crop":
        ww, wh = min(ww, w), min(wh, h)
    else:
        ww, wh = max(ww, w), max(wh, h)
    x0, y0 = (w - ww) // 2, (h - wh) // 2
    return x0, y0, x0 + ww, y0 + wh


def fit_image(frame: np.ndarray, dst_hw: tuple[int, int], how: str) -> np.ndarray:
    """``frame`` (H, W, ...) fitted to (height, width) ``dst_hw``: INTER_AREA to shrink (no aliasing),
    INTER_LINEAR to grow; pad's bars are zero."""
    dh, dw = dst_hw
    if frame.shape[:2] == (dh, dw):
        return frame
    x0, y0, x1, y1 = fit_window(frame.shape[:2], dst_hw, how)
    h, w = frame.shape[:2]
    if x0 < 0 or y0 < 0:
        frame = cv2.copyMakeBorder(frame, -y0, y1 - h, -x0, x1 - w, cv2.BORDER_CONSTANT, value=0)
    else:
        frame = frame[y0:y1, x0:x1]
    if frame.shape[:2] == (dh, dw):
        return np.ascontiguousarray(frame)
    shrink = dh * dw < frame.shape[0] * frame.shape[1]
    out = cv2.resize(np.ascontiguousarray(frame), (dw, dh), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return out.reshape(dh, dw, *frame.shape[2:])


def map_points(xy: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int], how: str) -> np.ndarray:
    """Source pixel coordinates (..., 2) as (x, y) -> the same points in the fitted frame's pixels."""
    x0, y0, x1, y1 = fit_window(src_hw, dst_hw, how)
    dh, dw = dst_hw
    scale = np.array([dw / (x1 - x0), dh / (y1 - y0)])
    return (np.asarray(xy, dtype=np.float64) - np.array([x0, y0])) * scale


def describe(src_hw: tuple[int, int], dst_hw: tuple[int, int], how: str) -> str:
    """One line saying what fitting does to a frame, e.g. for the import's and the predictor's log."""
    (h, w), (dh, dw) = src_hw, dst_hw
    x0, y0, x1, y1 = fit_window(src_hw, dst_hw, how)
    ww, wh = x1 - x0, y1 - y0
    then = f", then {ww}x{wh} -> {dw}x{dh}" if (ww, wh) != (dw, dh) else ""
    if how == "crop" and (ww, wh) != (w, h):
        return f"cropping the centre {ww}x{wh} of {w}x{h}{then} (fit crop)"
    if how == "pad" and (ww, wh) != (w, h):
        return f"padding {w}x{h} with black bars to {ww}x{wh}{then} (fit pad)"
    if h * dw != w * dh:
        return f"stretching {w}x{h} to {dw}x{dh} (fit stretch: the scene squashed)"
    return f"resizing {w}x{h} to {dw}x{dh} (fit {how})"
