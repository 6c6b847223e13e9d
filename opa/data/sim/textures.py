"""Procedural floor and wall textures: the painters of each texture family and ``make_texture``.

Every family (tiles, noise, stripes, gradient, marble, wood, gravel, fabric,
brick, terrazzo, concrete, flagstone) is a function that paints an RGB image
from two colours, a count and a seed; ``TEXTURE_FAMILIES`` says what each
family's randomised parameters span. No image files are shipped.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import cv2
import numpy as np


def _grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Texture coordinates (y, x) in [0, 1): one texture copy."""
    yy, xx = np.mgrid[0:size, 0:size] / size
    return yy, xx


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Per pixel, colour ``a`` where t = 0 to ``b`` where t = 1."""
    t = t[..., None]
    return a * (1 - t) + b * t


def _fractal(rng: np.random.Generator, size: int, low: float, beta: float = 1.0, aspect: float = 1.0) -> np.ndarray:
    """Noise in [0, 1] with amplitude ~ frequency**-beta from ``low`` cycles per texture up.

    White noise filtered in the Fourier domain is periodic, so a repeated texture
    has no seams, and one field carries every scale at once: beta 2 is classic
    turbulence (each octave half the amplitude of the one below), 1 equally
    strong at every scale (grainy), 3 smooth swirls; aspect > 1 stretches it along x.
    """
    fy = np.fft.fftfreq(size)[:, None] * size
    fx = np.fft.rfftfreq(size)[None, :] * size
    f = np.hypot(fy, fx * aspect)
    amp = np.where(f >= low, np.maximum(f, 1e-9) ** -beta, 0.0)
    t = np.fft.irfft2(np.fft.rfft2(rng.standard_normal((size, size))) * amp, s=(size, size))
    # A z-score clipped at 2.5 sigma, rather than min/max, so one extreme pixel
    # does not squash the contrast of the whole field.
    return np.clip(0.5 + t / (5 * t.std() + 1e-12), 0, 1)


def _cells(rng: np.random.Generator, size: int, n: int, warp: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Periodic Worley cells: an n x n grid of jittered seed points.

    Per pixel: distance to the nearest and second-nearest seed (in cell units)
    and the nearest's index (0..n*n-1). ``warp`` bends the coordinates with
    smooth noise (cell units), so that stones and slabs are not convex polygons.
    Worked out at half the resolution and enlarged: the distances are smooth,
    and textures are drawn per video, so the 4x saving shows in frames/s.
    """
    half = size // 2
    seeds = rng.uniform(0.1, 0.9, (n * n, 2)).astype(np.float32)
    y, x = ((np.mgrid[0:half, 0:half] + 0.5) * n / half).astype(np.float32)
    if warp:
        y += warp * (2 * _fractal(rng, half, 2, 2.5) - 1).astype(np.float32)
        x += warp * (2 * _fractal(rng, half, 2, 2.5) - 1).astype(np.float32)
    iy, ix = np.floor(y).astype(np.int32), np.floor(x).astype(np.int32)
    fy, fx = y - iy, x - ix
    d1 = np.full((half, half), np.inf, np.float32)
    d2 = d1.copy()
    ids = np.zeros((half, half), np.int32)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            idx = ((iy + dy) % n) * n + (ix + dx) % n
            s = seeds[idx]
            d = (fy - dy - s[..., 0]) ** 2 + (fx - dx - s[..., 1]) ** 2
            nearer = d < d1
            np.minimum(d2, d, out=d2)
            d2[nearer] = d1[nearer]
            ids[nearer] = idx[nearer]
            d1[nearer] = d[nearer]

    def grow(sq: np.ndarray) -> np.ndarray:
        # Padded by wrapping, so the enlarged field stays periodic (no seam where copies meet).
        big = cv2.resize(np.pad(np.sqrt(sq), 1, mode="wrap"), (size + 4, size + 4), interpolation=cv2.INTER_LINEAR)
        return big[2:-2, 2:-2]

    return grow(d1), grow(d2), ids.repeat(2, 0).repeat(2, 1)


def _piece_colours(rng: np.random.Generator, ids: np.ndarray, count: int, a, b, spread: float) -> np.ndarray:
    """Per pixel, the colour of its piece (stone, brick, slab): between a and b, own brightness and tint."""
    tone = rng.uniform(size=count)
    bright = rng.uniform(1 - spread, 1 + spread, count)
    tint = rng.uniform(-0.02, 0.02, (count, 3))
    colours = (a * (1 - tone[:, None]) + b * tone[:, None]) * bright[:, None] + tint
    return colours[ids]


def _paint_tiles(rng, a, b, n, size):
    """A checkerboard of n x n tiles in a and b with darker grout (easy's floor)."""
    yy, xx = _grid(size)
    t = (np.floor(xx * n) + np.floor(yy * n)) % 2
    grout = (np.mod(xx * n, 1) < 0.04) | (np.mod(yy * n, 1) < 0.04)
    return np.where(grout[..., None], 0.8 * np.minimum(a, b), _mix(a, b, t))


def _paint_stripes(rng, a, b, n, size):
    """n soft wavy stripes from a to b."""
    yy, xx = _grid(size)
    return _mix(a, b, 0.5 + 0.5 * np.sin(2 * math.pi * (xx * n + 0.3 * np.sin(2 * math.pi * yy * 2))))


def _paint_gradient(rng, a, b, n, size):
    """A vertical ramp from a to b."""
    yy, _ = _grid(size)
    return _mix(a, b, yy)


def _paint_noise(rng, a, b, n, size):
    """A few octaves of blocky random fields, tileable by construction (easy's wall)."""
    t = np.zeros((size, size))
    for octave in range(4):
        cells = 4 * 2**octave
        grid = rng.uniform(size=(cells, cells))
        t += np.kron(grid, np.ones((size // cells, size // cells))) / 2**octave
    return _mix(a, b, (t - t.min()) / (np.ptp(t) + 1e-9))


def _paint_marble(rng, a, b, n, size):
    """Turbulent sine veins: the phase of a sine, bent by multi-scale noise; its zero crossings,
    sharpened, are the veins. Integer frequencies keep it tileable.
    """
    yy, xx = _grid(size)
    ky = int(rng.integers(-n, n + 1))
    turb = _fractal(rng, size, 1, 2.0) - 0.5
    phase = math.pi * (n * xx + ky * yy) + rng.uniform(6, 12) * turb
    veins = (1 - np.abs(np.sin(phase))) ** rng.uniform(3, 12)
    fine = (1 - np.abs(np.sin(2 * phase + 8 * (_fractal(rng, size, 4, 2.0) - 0.5)))) ** 30
    cloud = _fractal(rng, size, 2, 2.0)
    base = _mix(a, a * 0.85 + b * 0.15, cloud)
    return _mix(base, b, np.clip(veins + 0.4 * fine, 0, 1))


def _paint_wood(rng, a, b, n, size):
    """Floorboards along x: growth rings (sharpened sines bent by slow noise, cut at another place
    of the log for each board), streaky grain noise along x, dark seams between boards and at
    one butt joint per board.
    """
    yy, xx = _grid(size)
    boards = int(rng.integers(2, 6))
    row = np.floor(yy * boards).astype(int)
    bend = _fractal(rng, size, 1, 2.5, aspect=3.0)
    phase = 2 * math.pi * (n * yy + rng.uniform(0, 1, boards)[row] * n + rng.uniform(2, 5) * bend)
    rings = (0.5 + 0.5 * np.sin(phase)) ** 3
    grain = _fractal(rng, size, 2, 1.2, aspect=12.0)
    t = np.clip(0.55 * rings + 0.45 * grain, 0, 1)
    img = _mix(a, b, t) * rng.uniform(0.85, 1.15, boards)[row][..., None]
    joint = np.mod(xx - rng.uniform(0, 1, boards)[row], 1.0) < 0.004
    seam = (np.mod(yy * boards, 1) < 0.012 * boards) | joint
    return np.where(seam[..., None], b * 0.5, img)


def _paint_gravel(rng, a, b, n, size):
    """Pebbles at two scales: large ones over a bed of smaller, each pebble its own colour, lit at
    its centre and dark where two meet; sand noise on top.
    """
    layers = []
    for cells in (n, 2 * n):
        d1, d2, ids = _cells(rng, size, cells, warp=0.35)
        colour = _piece_colours(rng, ids, cells * cells, a, b, 0.18)
        dome = np.clip(1.1 - 0.5 * d1, 0.6, 1.1)
        edge = np.clip((d2 - d1) / 0.25, 0, 1)
        layers.append((colour * (dome * (0.35 + 0.65 * edge))[..., None], edge))
    (big, big_edge), (small, _) = layers
    img = _mix(small * 0.75, big, np.clip(big_edge * 3, 0, 1))
    return img * (0.85 + 0.3 * _fractal(rng, size, size / 8, 0.5))[..., None]


def _paint_fabric(rng, a, b, n, size):
    """Woven threads: warp (colour a) and weft (colour b) pass over each other in a plain or twill
    pattern; each thread its own shade; mottling at several scales.
    """
    k = int(rng.integers(1, 4))  # 1: plain weave; 2, 3: twill (diagonal ribs)
    n -= n % (2 * k)  # whole weave repeats per texture copy, so copies join without a seam
    yy, xx = _grid(size)
    u, v = xx * n, yy * n
    i, j = np.floor(u).astype(int), np.floor(v).astype(int)
    over = (i + j) % (2 * k) < k
    warp_shade, weft_shade = rng.uniform(0.85, 1.15, n), rng.uniform(0.85, 1.15, n)
    bulge = np.where(over, np.sin(math.pi * (u - i)), np.sin(math.pi * (v - j)))
    colour = np.where(over[..., None], a * warp_shade[i % n][..., None], b * weft_shade[j % n][..., None])
    mottle = 0.5 * _fractal(rng, size, 1, 2.5) + 0.5 * _fractal(rng, size, 8, 1.5)
    return colour * ((0.55 + 0.45 * bulge) * (0.8 + 0.4 * mottle))[..., None]


def _paint_brick(rng, a, b, n, size):
    """Running bond: n rows (even, to tile), every other row shifted half a brick; each brick its
    own colour and surface noise; mortar (colour b) between.
    """
    rows = 2 * (n // 2)
    cols = max(2, rows // 2 + int(rng.integers(-1, 2)))
    yy, xx = _grid(size)
    r = np.floor(yy * rows).astype(int)
    u = xx * cols + 0.5 * (r % 2)
    c = np.floor(u).astype(int) % cols
    colour = _piece_colours(rng, r * cols + c, rows * cols, a, a * 0.7, 0.12)
    surface = _fractal(rng, size, 4, 1.5)
    width = rng.uniform(0.006, 0.014)  # mortar joint, in texture widths
    mortar = (np.mod(yy * rows, 1) < width * rows) | (np.mod(u, 1) < width * cols)
    return np.where(mortar[..., None], b * (0.9 + 0.2 * surface)[..., None], colour * (0.8 + 0.4 * surface)[..., None])


def _paint_terrazzo(rng, a, b, n, size):
    """Stone chips of several sizes and colours set in a speckled cement (colour a)."""
    img = _mix(a, a * 0.9, _fractal(rng, size, 8, 0.7))
    for cells in (n, 2 * n):
        d1, _, ids = _cells(rng, size, cells, warp=0.3)
        chip = d1 < rng.uniform(0.15, 0.42, cells * cells)[ids]
        dark = np.clip(b * 0.45, 0, 1)
        colour = _piece_colours(rng, ids, cells * cells, b, dark, 0.2)
        img = np.where(chip[..., None], colour, img)
    return img


def _paint_concrete(rng, a, b, n, size):
    """Cast concrete: grey mottling at every scale, slow stains, small dark pores, and the seams of
    the formwork panels (n // 4 + 1 across).
    """
    yy, xx = _grid(size)
    t = 0.6 * _fractal(rng, size, 1, 1.5) + 0.4 * _fractal(rng, size, 1, 2.5)
    img = _mix(a, b, t)
    pores = _fractal(rng, size, size / 10, 0.3) < 0.12
    panels = n // 4 + 1
    seam = (np.mod(xx * panels, 1) < 0.004 * panels) | (np.mod(yy * panels, 1) < 0.004 * panels)
    return img * np.where(pores | seam, 0.6, 1.0)[..., None]


def _paint_flagstone(rng, a, b, n, size):
    """Irregular stone slabs (n x n cells, warped), each its own colour, with a fine stone surface
    and recessed grout (colour b) between them.
    """
    d1, d2, ids = _cells(rng, size, n, warp=0.3)
    colour = _piece_colours(rng, ids, n * n, a, a * 0.75, 0.15)
    surface = 0.6 * _fractal(rng, size, 3, 1.6) + 0.4 * _fractal(rng, size, size / 16, 0.5)
    slab = colour * (0.75 + 0.5 * surface)[..., None]
    return _mix(b, slab, np.clip((d2 - d1) / 0.06, 0, 1))


HSVBox = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]


@dataclass(frozen=True)
class TextureFamily:
    """How one kind of floor or wall texture is painted and what its randomised parameters span."""

    paint: Callable[[np.random.Generator, np.ndarray, np.ndarray, int, int], np.ndarray]
    tiles: tuple[int, int] = (3, 12)  # the family's count per texture copy (tiles, veins, rings, cells, threads, rows)
    colours: tuple[HSVBox, HSVBox] | None = None  # (hue, sat, value) boxes of rgb1 and rgb2; None: a muted pair
    swap: float = 0.0  # chance of swapping rgb1 and rgb2 (dark marble with light veins)
    span: tuple[float, float] = (4.0, 10.0)  # world units one texture copy covers
    gloss: float = 0.3  # specular and shininess of the surface: polished stone shines, fabric does not


TEXTURE_FAMILIES: dict[str, TextureFamily] = {
    "tiles": TextureFamily(_paint_tiles),
    "noise": TextureFamily(_paint_noise),
    "stripes": TextureFamily(_paint_stripes),
    "gradient": TextureFamily(_paint_gradient, span=(20, 40)),  # cannot tile: one copy spans the room
    # colours: (hue, saturation, value) ranges of rgb1, then of rgb2.
    "marble": TextureFamily(_paint_marble, tiles=(1, 4), span=(3, 8), gloss=0.6, swap=0.3,
                            colours=(((0.05, 0.6), (0, 0.1), (0.7, 0.95)), ((0, 0.6), (0, 0.25), (0.15, 0.5)))),
    "wood": TextureFamily(_paint_wood, tiles=(6, 20), span=(3, 7), gloss=0.35,
                          colours=(((0.05, 0.1), (0.3, 0.6), (0.45, 0.85)), ((0.03, 0.08), (0.4, 0.7), (0.2, 0.45)))),
    "gravel": TextureFamily(_paint_gravel, tiles=(6, 14), span=(1.5, 4), gloss=0.1,
                            colours=(((0.05, 0.15), (0.05, 0.3), (0.45, 0.8)), ((0, 0.6), (0, 0.15), (0.25, 0.5)))),
    "fabric": TextureFamily(_paint_fabric, tiles=(24, 80), span=(1.5, 4), gloss=0.05,
                            colours=(((0, 1), (0.1, 0.45), (0.3, 0.75)), ((0, 1), (0.1, 0.45), (0.25, 0.7)))),
    "brick": TextureFamily(_paint_brick, tiles=(6, 18), span=(3, 6), gloss=0.1,
                           colours=(((0, 0.07), (0.35, 0.6), (0.35, 0.7)), ((0.05, 0.15), (0, 0.12), (0.55, 0.8)))),
    "terrazzo": TextureFamily(_paint_terrazzo, tiles=(8, 20), span=(2, 5), gloss=0.5,
                              colours=(((0, 1), (0, 0.12), (0.6, 0.9)), ((0, 1), (0.1, 0.4), (0.25, 0.7)))),
    "concrete": TextureFamily(_paint_concrete, tiles=(2, 12), span=(4, 10), gloss=0.15,
                              colours=(((0.05, 0.6), (0, 0.06), (0.5, 0.75)), ((0.05, 0.6), (0, 0.08), (0.3, 0.5)))),
    "flagstone": TextureFamily(_paint_flagstone, tiles=(3, 7), span=(4, 9), gloss=0.2,
                               colours=(((0.05, 0.6), (0.03, 0.15), (0.35, 0.65)), ((0.05, 0.15), (0, 0.1), (0.2, 0.4)))),
}
RANDOM_TEXTURE_SIZE = 384  # pixels of a randomised look's textures: 256 aliases fabric threads and pores, 512 costs frames/s


def make_texture(spec: dict[str, Any]) -> np.ndarray:
    """A procedural RGB texture of family ``spec["kind"]`` (see TEXTURE_FAMILIES); no image files shipped."""
    rng = np.random.default_rng(spec["seed"])
    size = spec.get("size", 256)
    img = TEXTURE_FAMILIES[spec["kind"]].paint(rng, np.array(spec["rgb1"]), np.array(spec["rgb2"]), spec["tiles"], size)
    img = img + rng.normal(0, 0.015, img.shape)  # a little grain, so surfaces are not flat colour
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)
