"""Figures of pseudo labels like the paper's Fig. 4: frame t, frame t+1, flow magnitude, pseudo masks."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import cv2
import numpy as np

from opa.data import store
from opa.io import atomic_write_bytes, encode_png
from opa.motion.flow import FlowFn
from opa.motion.hulls import flow_at_model_size, object_flow

if TYPE_CHECKING:
    from opa.motion.pseudo_labels import PseudoLabelConfig


PALETTE = np.array([[255, 255, 255], [255, 150, 40], [64, 200, 255], [255, 90, 255], [120, 255, 90], [255, 220, 0]],
                   np.uint8)


def _panel(img: np.ndarray, title: str, scale: int) -> np.ndarray:
    img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    head = np.full((18, img.shape[1], 3), 255, np.uint8)
    cv2.putText(head, title, (3, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([head, img], axis=0)


def render_figure(frame_t: np.ndarray, frame_t1: np.ndarray, flow: np.ndarray, masks: list[np.ndarray],
                  threshold_px: float, flow_title: str = "flow", background: int = 0) -> np.ndarray:
    """frame t | frame t+1 | flow magnitude (threshold outlined) | pseudo masks on frame t, as one RGB image.

    ``masks`` are the labels kept; ``background`` counts the moving regions dropped as background (named in the
    last panel's title, not drawn: the figure shows what the segmenter learns from).
    """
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
              _panel(overlay, f"{len(masks)} pseudo mask(s)" + (f", {background} background" if background else ""),
                     scale)]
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
        fig = render_figure(a, b, flow, masks, cfg.threshold_px, "flow less the camera's" if compensated else "flow",
                            sum(fr.get("dropped", {}).values()))
        paths.append(atomic_write_bytes(out_dir / f"{split}-{name}-{t:05d}.png", encode_png(fig)))
    return paths
