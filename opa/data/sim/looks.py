"""The look of a scene: which floor and wall textures and lights a video gets.

"easy" is fixed; "hard" (training) and "unseen" (test sets) draw per video from
``LOOKS``, two sets of ranges that share no texture family and no value.
"""
from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from opa.data.sim.textures import RANDOM_TEXTURE_SIZE, TEXTURE_FAMILIES


@dataclass(frozen=True)
class LookRanges:
    """What a randomised look draws from, per video.

    ``hard`` (for training) and ``unseen`` (for testing) share no texture family
    and no value of any range below, so that a test set in the unseen look has
    textures, light colours, light directions, ambient levels and camera poses
    that a model trained on hard never saw. Intervals are half-open [lo, hi).
    """

    families: tuple[str, ...]  # floor and wall texture families (see TEXTURE_FAMILIES)
    warmth: tuple[float, float]  # |light tint|: 0 white, 1 the full warm (orange) or cool (blue) colour
    key_azimuth: tuple[float, float]  # degrees the shadow-casting light comes from; 0 = from the camera's side
    ambient: tuple[float, float]
    elevation: tuple[float, float]  # degrees added to cfg.elevation
    distance: tuple[float, float]  # camera distance as a multiple of the framing distance
    azimuth: tuple[float, float]  # |camera azimuth| in degrees, to either side


LOOKS: dict[str, LookRanges] = {
    "hard": LookRanges(
        families=("tiles", "noise", "stripes", "gradient", "marble", "wood", "gravel", "fabric"),
        warmth=(0.0, 0.5), key_azimuth=(-75.0, 75.0), ambient=(0.12, 0.3),
        elevation=(-10.0, 10.0), distance=(0.9, 1.15), azimuth=(0.0, 10.0),
    ),
    "unseen": LookRanges(
        families=("brick", "terrazzo", "concrete", "flagstone"),
        warmth=(0.5, 0.8), key_azimuth=(105.0, 255.0), ambient=(0.3, 0.42),
        elevation=(10.0, 20.0), distance=(1.15, 1.3), azimuth=(10.0, 20.0),
    ),
}
KEY_ALTITUDE = (30.0, 70.0)  # degrees above the horizon of the shadow-casting light, in both looks


def _muted_pair(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Two muted colours, a grey level with a slight tint, so objects' pure colours stand out."""
    base = np.clip(rng.uniform(0.2, 0.8) + rng.uniform(-0.12, 0.12, 3), 0, 1)
    other = np.clip(base * rng.uniform(0.6, 1.1) + rng.uniform(-0.06, 0.06, 3), 0, 1)
    return base, other


def _hsv(rng: np.random.Generator, box: tuple[tuple[float, float], ...]) -> np.ndarray:
    """An RGB colour drawn uniformly from a (hue, saturation, value) box."""
    return np.array(colorsys.hsv_to_rgb(*(rng.uniform(lo, hi) for lo, hi in box)))


def _sample_texture(rng: np.random.Generator, families: tuple[str, ...]) -> dict[str, Any]:
    """A floor or wall texture: family, its colours, scale, seed and size in the world."""
    kind = str(rng.choice(families))
    fam = TEXTURE_FAMILIES[kind]
    if fam.colours is None:
        a, b = _muted_pair(rng)
    else:
        a, b = _hsv(rng, fam.colours[0]), _hsv(rng, fam.colours[1])
        if rng.uniform() < fam.swap:
            a, b = b, a
    return {
        "kind": kind,
        "rgb1": [round(float(x), 4) for x in a],
        "rgb2": [round(float(x), 4) for x in b],
        "tiles": int(rng.integers(*fam.tiles)),
        "seed": int(rng.integers(2**31)),
        "span": round(float(rng.uniform(*fam.span)), 3),
        "gloss": fam.gloss,
        "size": RANDOM_TEXTURE_SIZE,
    }


def light_colour(warmth: float) -> np.ndarray:
    """RGB gains of a light: warmth > 0 towards tungsten orange, < 0 towards overcast blue.

    Normalised to a mean of 1, so that tinting changes a light's colour, not its strength.
    """
    target = np.array([1.0, 0.78, 0.52]) if warmth > 0 else np.array([0.62, 0.8, 1.0])
    c = 1 + abs(warmth) * (target - 1)
    return c / c.mean()


def _sample_look(rng: np.random.Generator, look: str) -> dict[str, Any]:
    """Floor/wall textures and lights: fixed for "easy", drawn from ``LOOKS[look]`` otherwise."""
    if look == "easy":
        return {
            "floor": {"kind": "tiles", "rgb1": [0.55, 0.55, 0.55], "rgb2": [0.35, 0.35, 0.35], "tiles": 8, "seed": 1},
            "wall": {"kind": "noise", "rgb1": [0.65, 0.65, 0.7], "rgb2": [0.55, 0.55, 0.6], "tiles": 4, "seed": 2},
            "lights": [
                {"dir": [-0.3, 0.5, -1.0], "diffuse": 0.5, "shadow": True},
                {"dir": [0.5, 0.5, -1.0], "diffuse": 0.2, "shadow": False},
                {"dir": [-0.5, 0.5, -1.0], "diffuse": 0.2, "shadow": False},
                {"dir": [0.0, 1.0, -0.3], "diffuse": 0.15, "shadow": False},
                {"dir": [0.0, -0.3, -1.0], "diffuse": 0.15, "shadow": False},
            ],
            "ambient": 0.25,
        }
    r = LOOKS[look]
    floor, wall = _sample_texture(rng, r.families), _sample_texture(rng, r.families)
    # One key light casts the shadows; sun-and-sky-like, the fills and the ambient get
    # the opposite tint at half strength, so a warm key comes with cool shadows.
    warmth = float(rng.choice([-1.0, 1.0]) * rng.uniform(*r.warmth))
    azimuth, altitude = float(rng.uniform(*r.key_azimuth)), float(rng.uniform(*KEY_ALTITUDE))
    az, alt = math.radians(azimuth), math.radians(altitude)
    key_dir = [-math.sin(az) * math.cos(alt), math.cos(az) * math.cos(alt), -math.sin(alt)]
    key, fill = light_colour(warmth), light_colour(-warmth / 2)
    lights = [{"dir": [round(x, 5) for x in key_dir], "diffuse": round(float(rng.uniform(0.35, 0.6)), 4),
               "shadow": True, "colour": [round(float(x), 4) for x in key]}]
    for _ in range(4):
        d = [float(rng.uniform(-1, 1)), float(rng.uniform(-0.2, 1)), float(-rng.uniform(0.3, 1.0))]
        lights.append({"dir": [round(x, 5) for x in d], "diffuse": round(float(rng.uniform(0.05, 0.2)), 4),
                       "shadow": False, "colour": [round(float(x), 4) for x in fill]})
    return {
        "floor": floor, "wall": wall, "lights": lights,
        "ambient": round(float(rng.uniform(*r.ambient)), 4),
        "ambient_colour": [round(float(x), 4) for x in fill],
        "key_light": {"warmth": round(warmth, 4), "azimuth": round(azimuth, 3), "altitude": round(altitude, 3)},
    }
