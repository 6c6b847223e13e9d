"""Pictures for people: mask overlays, image grids, GIFs and a plain HTML index.

Every stage that has something to look at (ground truth, pseudo labels,
detections, predictions) draws with these, so they all look alike.
"""
from __future__ import annotations

import html
import io
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
from PIL import Image

from opa.io import atomic_write_bytes, atomic_write_text

# Distinct overlay colours (RGB), cycled by object index.
PALETTE = np.array([
    (230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
    (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128), (170, 110, 40),
], dtype=np.uint8)


def overlay(frame: np.ndarray, masks: Sequence[np.ndarray] = (), boxes: Sequence[Sequence[float] | None] = (),
            alpha: float = 0.5, scale: int = 1) -> np.ndarray:
    """``frame`` (RGB uint8) with each mask tinted and each box outlined in its own colour.

    ``scale`` enlarges the picture (nearest neighbour) before drawing so thin
    outlines stay visible on small frames.
    """
    out = frame.astype(np.float32)
    for i, m in enumerate(masks):
        if m is None:
            continue
        c = PALETTE[i % len(PALETTE)].astype(np.float32)
        m = m.astype(bool)
        out[m] = (1 - alpha) * out[m] + alpha * c
    out = np.clip(out, 0, 255).astype(np.uint8)
    if scale > 1:
        out = cv2.resize(out, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    for i, b in enumerate(boxes):
        if b is None:
            continue
        x0, y0, x1, y1 = (int(round(v * scale)) for v in b)
        color = tuple(int(v) for v in PALETTE[i % len(PALETTE)])
        cv2.rectangle(out, (x0, y0), (max(x0, x1 - 1), max(y0, y1 - 1)), color, 1)
    return out


def grid(rows: Sequence[Sequence[np.ndarray]], pad: int = 2, fill: int = 255) -> np.ndarray:
    """Tile RGB images of one size into rows, with ``pad`` pixels of ``fill`` between them."""
    h, w = rows[0][0].shape[:2]
    ncol = max(len(r) for r in rows)
    out = np.full((len(rows) * (h + pad) - pad, ncol * (w + pad) - pad, 3), fill, np.uint8)
    for i, row in enumerate(rows):
        for j, img in enumerate(row):
            if img.shape[:2] != (h, w):
                img = cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST)
            out[i * (h + pad): i * (h + pad) + h, j * (w + pad): j * (w + pad) + w] = img
    return out


def gif_bytes(frames: Sequence[np.ndarray], fps: float = 8.0) -> bytes:
    """An endlessly looping GIF of RGB uint8 frames."""
    images = [Image.fromarray(f) for f in frames]
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:],
                   duration=max(20, int(round(1000 / fps))), loop=0)
    return buf.getvalue()


def write_gif(path: str | Path, frames: Sequence[np.ndarray], fps: float = 8.0) -> Path:
    return atomic_write_bytes(path, gif_bytes(frames, fps))


def write_index(path: str | Path, title: str, items: Sequence[tuple[str, str]]) -> Path:
    """A self-contained HTML page of (caption, relative image path) entries."""
    body = "\n".join(
        f'<figure><img src="{html.escape(src)}" loading="lazy"><figcaption>{html.escape(cap)}</figcaption></figure>'
        for cap, src in items
    )
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;margin:1em}} figure{{display:inline-block;margin:.5em;vertical-align:top}}
img{{image-rendering:pixelated;max-width:100%}} figcaption{{font-size:small;color:#444}}</style></head>
<body><h1>{html.escape(title)}</h1>
{body}
</body></html>
"""
    return atomic_write_text(path, page)


def to_uint8(x) -> np.ndarray:
    """A (3, H, W) float tensor in [0, 1] as an (H, W, 3) uint8 RGB image."""
    return (x.detach().float().clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255).round().astype(np.uint8)


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Save a matplotlib figure as PNG atomically (temporary name, then rename) and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    tmp.replace(path)
    return path


def caption(img: np.ndarray, text: str, height: int = 14) -> np.ndarray:
    """``img`` with ``text`` written on a white strip above it (for row and column labels)."""
    strip = np.full((height, img.shape[1], 3), 255, np.uint8)
    scale = height / 30.0
    cv2.putText(strip, text, (2, height - 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([strip, img], 0)


def label_rows(rows: Sequence[Sequence[np.ndarray]], labels: Sequence[str]) -> list[list[np.ndarray]]:
    """Prefix each row of a grid with a tile (the size of its images, as ``grid`` wants) holding its label."""
    out = []
    for row, text in zip(rows, labels):
        tile = np.full(row[0].shape, 255, np.uint8)
        for i, line in enumerate(text.split("\n")):
            cv2.putText(tile, line, (3, 14 + 14 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
        out.append([tile, *row])
    return out
