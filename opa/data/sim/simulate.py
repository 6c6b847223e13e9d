"""ShapeStacks-style falling block stacks, simulated and rendered with MuJoCo.

After Groth et al. (ShapeStacks) as used by CVP and OPA: a stack of 2-6
objects (cuboids, or cuboids, cylinders and spheres), made unstable by a
centre-of-mass violation at one level ("vcom=k": the centre of mass of what
rests on object k lies 0.05 outside k's top face) or, in mixed-shape scenes,
by a non-flat support ("vpsf=k": object k is a sphere or lying cylinder).
Physics timestep 0.003 s, a frame every 42 steps, 32 frames.

Ground truth per frame (segmentation rendering and camera projection) is kept
beside the frames for evaluation; OPA itself never trains on it.
"""
from __future__ import annotations

import colorsys
import math
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

# MuJoCo picks its GL backend at import; headless machines need EGL.
os.environ.setdefault("MUJOCO_GL", "egl")

try:
    # Once Mesa's EGL has rendered, a first import of triton (pulled in by
    # torchvision.ops, hence Mask R-CNN) segfaults the process, seemingly over
    # their two LLVMs. Loading triton first avoids it, so that simulating and
    # then training in one process works.
    import triton  # noqa: F401
except ImportError:  # CPU-only torch builds come without it
    pass

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from opa import config as config_lib  # noqa: E402
from opa.config import option  # noqa: E402
from opa.data import store  # noqa: E402
from opa.io import encode_png, read_json  # noqa: E402

COLORS: dict[str, tuple[float, float, float]] = {
    "red": (1.0, 0.0, 0.0),
    "green": (0.0, 1.0, 0.0),
    "blue": (0.0, 0.0, 1.0),
    "yellow": (1.0, 1.0, 0.0),
    "cyan": (0.0, 1.0, 1.0),
    "magenta": (1.0, 0.0, 1.0),
}
SIZE_RANGE = (0.5, 1.0)  # ShapeStacks: cuboid sides, cylinder diameter/height, sphere diameter
VCOM_MARGIN = 0.05  # how far outside the top face a violated centre of mass lies
GAP = 1e-3  # vertical clearance between stacked objects, so nothing starts interpenetrating
FRAMING = 1.0  # camera distance per unit of stack height and tan(fovy/2): the stack spans half the image


@dataclass
class SimConfig:
    """Settings of ``opa simulate``; ``configs/simulate*.yaml`` hold presets."""

    videos: int = option(20, "number of videos in the whole dataset (all shards)")
    frames: int = option(32, "frames per video")
    size: int = option(224, "rendered image size in pixels (square)")
    min_height: int = option(2, "fewest objects in a stack")
    max_height: int = option(6, "most objects in a stack")
    shapes: Literal["blocks", "ccs"] = option("blocks", "blocks: cuboids only; ccs: cuboids, cylinders, spheres")
    look: Literal["easy", "hard", "unseen"] = option(
        "easy", "easy: fixed textures and light. hard (training): per video, floor/wall textures from tiles, noise, "
        "stripes, gradient, marble, wood, gravel, fabric; light tint below 0.5; key light within 75 deg of the "
        "camera's side; ambient 0.12-0.30; camera elevation within 10 deg of --elevation, distance 0.90-1.15x, "
        "azimuth within 10 deg. unseen (test sets) draws none of hard's values: brick, terrazzo, concrete, "
        "flagstone; tint 0.5-0.8; key light from behind (105-255 deg); ambient 0.30-0.42; elevation 10-20 deg "
        "above --elevation, distance 1.15-1.30x, azimuth 10-20 deg")
    stable_fraction: float = option(0.0, "share of stacks built without a violation (they stay up)")
    vpsf_fraction: float = option(0.5, "in ccs scenes, share of unstable stacks that fail by a non-flat support")
    unique_colors: bool = option(True, "every object of a stack a different colour")
    timestep: float = option(0.003, "physics timestep in seconds")
    steps_per_frame: int = option(42, "physics steps between frames")
    fovy: float = option(45.0, "camera vertical field of view in degrees")
    elevation: float = option(15.0, "camera looks down at this many degrees (hard: within 10 of it; unseen: 10-20 more)")
    camera_motion: Literal["none", "pan", "dolly"] = option(
        "none", "how the camera moves during a video: none; pan: it turns about the vertical through its position "
        "(left or right, drawn per video), so the whole background slides across the image; dolly: it moves "
        "along its view towards or away from the stack, so the background grows or shrinks about the centre")
    camera_speed: float = option(0.6, "pan: degrees the camera turns per frame (0.6: about 1.3 px a frame at 112 "
                                      "px); dolly: per cent of its distance it moves per frame")
    seed: int = option(0, "run seed; video i is seeded from (seed, i)")
    splits: str = option("0.8,0.1,0.1", "train,val,test fractions")
    workers: int = option(1, "parallel rendering processes")
    shard: str | None = option(None, "I/N: render only videos with index % N == I (cluster array jobs)")

    def __post_init__(self) -> None:
        if not 1 <= self.min_height <= self.max_height:
            raise ValueError(f"need 1 <= min_height <= max_height, got {self.min_height}, {self.max_height}")
        if self.max_height > len(COLORS) and self.unique_colors:
            raise ValueError(f"unique_colors allows at most {len(COLORS)} objects, max_height is {self.max_height}")
        if self.min_height < 2 and self.stable_fraction < 1:
            raise ValueError("a falling stack needs at least 2 objects (min_height >= 2)")
        if self.frames < 1 or self.size < 16 or self.videos < 0:
            raise ValueError("frames >= 1, size >= 16 and videos >= 0 are required")
        if not 0 <= self.stable_fraction <= 1 or not 0 <= self.vpsf_fraction <= 1:
            raise ValueError("stable_fraction and vpsf_fraction are fractions in [0, 1]")
        if self.camera_motion not in ("none", "pan", "dolly") or self.camera_speed < 0:
            raise ValueError(f"camera_motion must be none, pan or dolly and camera_speed >= 0, got "
                             f"{self.camera_motion!r}, {self.camera_speed}")
        if self.camera_motion == "dolly" and self.camera_speed * (self.frames - 1) >= 50:
            raise ValueError(f"a dolly of camera_speed {self.camera_speed} % a frame over {self.frames} frames moves "
                             f"the camera half its distance or more, into the stack; use a camera_speed under "
                             f"{50 / max(self.frames - 1, 1):.3g}")
        store.parse_splits(self.splits)
        parse_shard(self.shard)


def parse_shard(text: str | None) -> tuple[int, int]:
    """``"I/N"`` -> (I, N) with 0 <= I < N; None -> (0, 1)."""
    if text is None:
        return 0, 1
    try:
        i, n = (int(p) for p in str(text).split("/"))
    except ValueError:
        raise ValueError(f"shard must look like I/N (e.g. 0/4), got {text!r}") from None
    if not 0 <= i < n:
        raise ValueError(f"shard {text!r}: need 0 <= I < N")
    return i, n


# ---------------------------------------------------------------- scene sampling


@dataclass
class Obj:
    shape: Literal["cuboid", "cylinder", "lying_cylinder", "sphere"]
    dims: tuple[float, ...]  # cuboid: sides (x, y, z); cylinder: (diameter, height); sphere: (diameter,)
    yaw: float
    color: str
    pos: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])

    @property
    def height(self) -> float:
        if self.shape == "cuboid":
            return self.dims[2]
        if self.shape == "cylinder":
            return self.dims[1]
        return self.dims[0]  # sphere and lying cylinder: the diameter

    @property
    def volume(self) -> float:
        if self.shape == "cuboid":
            return self.dims[0] * self.dims[1] * self.dims[2]
        if self.shape in ("cylinder", "lying_cylinder"):
            return math.pi * (self.dims[0] / 2) ** 2 * self.dims[1]
        return 4 / 3 * math.pi * (self.dims[0] / 2) ** 3

    @property
    def flat_top(self) -> bool:
        return self.shape in ("cuboid", "cylinder")


@dataclass
class Scene:
    """Everything random about one video, drawn from its own seed."""

    seed: int
    objects: list[Obj]
    violation: Literal["vcom", "vpsf"] | None
    level: int  # 1 = bottom object; 0 when stable
    camera: dict[str, float]
    look: dict[str, Any]


def video_seed(seed: int, index: int) -> int:
    """The seed of video ``index``: derived from the run seed, so one video can be regenerated alone."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def _sample_object(rng: np.random.Generator, shape: str, color: str) -> Obj:
    lo, hi = SIZE_RANGE
    yaw = float(rng.uniform(0, 2 * math.pi))
    if shape == "cuboid":
        dims = tuple(float(x) for x in rng.uniform(lo, hi, 3))
    elif shape in ("cylinder", "lying_cylinder"):
        dims = tuple(float(x) for x in rng.uniform(lo, hi, 2))
    else:
        dims = (float(rng.uniform(lo, hi)),)
    return Obj(shape=shape, dims=dims, yaw=yaw, color=color)  # type: ignore[arg-type]


def _support_offset(rng: np.random.Generator, support: Obj, violate: bool) -> np.ndarray:
    """Horizontal offset (world frame) of the centre of mass above ``support`` from its centre.

    Inside the central 50% of the top face, or, when ``violate``, 0.05 outside it.
    A non-flat support gets a small offset: balancing on a point fails anyway.
    """
    if support.shape == "cuboid":
        half = np.array(support.dims[:2]) / 2
        local = rng.uniform(-0.5, 0.5, 2) * half  # central 50% of each side
        if violate:
            axis = int(rng.integers(2))
            local[axis] = rng.choice([-1.0, 1.0]) * (half[axis] + VCOM_MARGIN)
    elif support.shape == "cylinder":
        r = support.dims[0] / 2
        angle = rng.uniform(0, 2 * math.pi)
        radius = r + VCOM_MARGIN if violate else 0.5 * r * math.sqrt(rng.uniform())
        local = radius * np.array([math.cos(angle), math.sin(angle)])
    elif support.shape == "lying_cylinder":
        # Its top is a line along local y: only an offset across it (local x) makes things roll off.
        local = np.array([rng.choice([-1.0, 1.0]) * rng.uniform(0.03, 0.1), 0.0])
    else:
        angle = rng.uniform(0, 2 * math.pi)
        local = rng.uniform(0.03, 0.1) * np.array([math.cos(angle), math.sin(angle)])
    c, s = math.cos(support.yaw), math.sin(support.yaw)
    return np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])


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


def _sample_camera(rng: np.random.Generator, cfg: SimConfig, objs: list[Obj], height: float) -> dict[str, float]:
    """Where the camera looks from: fixed framing for "easy", drawn from ``LOOKS[cfg.look]`` otherwise."""
    # Distance at which the stack's height spans the middle half of the image
    # (short stacks framed as if 2 units tall, so one block is at most about a
    # third of the image wide). A middle third made blocks of tall stacks ~9 px
    # at 112, too small for flow and detection; falling blocks mostly stay in view.
    framing = FRAMING * max(height, 2.0) / math.tan(math.radians(cfg.fovy) / 2)
    centre_x = float(np.mean([o.pos[0] for o in objs]))
    camera = {
        "fovy": cfg.fovy,
        "elevation": cfg.elevation,
        "azimuth": 0.0,
        "distance": framing,
        "lookat_x": centre_x,
        "lookat_y": float(np.mean([o.pos[1] for o in objs])),
        "lookat_z": height / 2,
        "stack_height": height,
    }
    if cfg.look == "easy":
        return camera
    r = LOOKS[cfg.look]
    scale = float(rng.uniform(*r.distance))
    camera.update(
        elevation=cfg.elevation + float(rng.uniform(*r.elevation)),
        azimuth=float(rng.choice([-1.0, 1.0]) * rng.uniform(*r.azimuth)),
        distance=framing * scale,
        distance_scale=scale,
        lookat_x=centre_x + float(rng.uniform(-0.05, 0.05)) * height,
        lookat_z=height / 2 + float(rng.uniform(-0.05, 0.05)) * height,
    )
    return camera


def sample_scene(cfg: SimConfig, index: int) -> Scene:
    """Draw the stack, its violation, camera and look of video ``index`` (no physics yet)."""
    seed = video_seed(cfg.seed, index)
    rng = np.random.default_rng(seed)
    n = int(rng.integers(cfg.min_height, cfg.max_height + 1))
    names = list(COLORS)
    colors = list(rng.permutation(names)[:n]) if cfg.unique_colors else list(rng.choice(names, n))

    stable = rng.uniform() < cfg.stable_fraction
    violation: Literal["vcom", "vpsf"] | None = None
    level = 0
    if not stable:
        use_vpsf = cfg.shapes == "ccs" and rng.uniform() < cfg.vpsf_fraction
        violation = "vpsf" if use_vpsf else "vcom"
        level = int(rng.integers(1, n))  # 1..n-1: there is something above it

    objs: list[Obj] = []
    for k in range(1, n + 1):
        if cfg.shapes == "blocks":
            shape = "cuboid"
        elif violation == "vpsf" and k == level:
            shape = str(rng.choice(["sphere", "lying_cylinder"]))
        elif k == n:
            shape = str(rng.choice(["cuboid", "cylinder", "lying_cylinder", "sphere"]))
        else:
            shape = str(rng.choice(["cuboid", "cylinder"]))
        objs.append(_sample_object(rng, shape, str(colors[k - 1])))

    # Place top-down: each support sits so that the centre of mass of everything
    # above it has the sampled offset from its centre.
    xy = [np.zeros(2) for _ in objs]
    for k in range(n - 2, -1, -1):
        above = objs[k + 1:]
        masses = np.array([o.volume for o in above])
        com = sum(m * p for m, p in zip(masses, xy[k + 1:])) / masses.sum()
        violate = violation == "vcom" and k + 1 == level
        xy[k] = com - _support_offset(rng, objs[k], violate)
    base = xy[0].copy()
    z = 0.0
    for o, p in zip(objs, xy):
        o.pos = [float(p[0] - base[0]), float(p[1] - base[1]), z + o.height / 2 + GAP]
        z += o.height + GAP

    camera = _sample_camera(rng, cfg, objs, z)
    if cfg.camera_motion != "none":
        # Its own stream: the stack, look and pose of every video are those of the same seed without motion.
        sign = float(np.random.default_rng([seed, 1]).choice([-1.0, 1.0]))
        camera.update(motion=cfg.camera_motion, speed=sign * cfg.camera_speed)
    return Scene(seed=seed, objects=objs, violation=violation, level=level, camera=camera, look=_sample_look(rng, cfg.look))


def scene_name(cfg: SimConfig, scene: Scene, index: int) -> str:
    """ShapeStacks-like name: ``blocks-easy-h=3-vcom=1-vpsf=0-v=00006``."""
    vcom = scene.level if scene.violation == "vcom" else 0
    vpsf = scene.level if scene.violation == "vpsf" else 0
    return f"{cfg.shapes}-{cfg.look}-h={len(scene.objects)}-vcom={vcom}-vpsf={vpsf}-v={index:05d}"


# ---------------------------------------------------------------- textures and MJCF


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


def _vec(v: Any) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _camera_pose(cam: dict[str, Any], frame: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera position and its right/up axes (MuJoCo cameras look along -z) at video frame ``frame``.

    A panning camera (``cam["motion"]``) turns ``speed`` degrees a frame about the vertical through its
    position; a dollying one moves ``speed`` per cent of its distance a frame along its view (positive: closer).
    """
    el, az = math.radians(cam["elevation"]), math.radians(cam["azimuth"])
    look = np.array([cam["lookat_x"], cam["lookat_y"], cam["lookat_z"]])
    back = np.array([-math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])
    pos = look + cam["distance"] * back
    fwd = -back
    motion, speed = cam.get("motion", "none"), float(cam.get("speed", 0.0)) * frame
    if motion == "pan":
        a = math.radians(speed)
        turn = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        fwd = turn @ fwd
    elif motion == "dolly":
        pos = pos + speed / 100 * cam["distance"] * fwd
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return pos, right, up


def _surface(spec: dict[str, Any], easy_repeat: int | None) -> str:
    """Material attributes that scale a texture on its surface and set how much it shines.

    Easy's textures repeat ``easy_repeat`` times over each geom (stretched on
    the walls, kept as they were); randomised ones cover ``span`` world units
    on every surface, so bricks and planks keep their proportions and size.
    """
    if easy_repeat is not None:
        return f'texrepeat="{easy_repeat} {easy_repeat}"'
    # With texuniform, MuJoCo repeats a 2d texture texrepeat times per 2 world units.
    r = 2 / spec["span"]
    return f'texrepeat="{r:.6g} {r:.6g}" texuniform="true" specular="{spec["gloss"]}" shininess="{spec["gloss"]}"'


def _wall_faces(cx: float, wall: float) -> str:
    """Visual planes on the walls' inner faces, which randomised looks show instead of the wall boxes.

    The boxes stay for collisions but hidden (group 3); the faces collide with
    nothing and are drawn as decoration (``Simulation.update_scene``), which
    MuJoCo never lets cast shadows, so a key light from behind or the side does
    not leave the stack in the walls' shadow. A plane also maps a texuniform
    texture upright, where the back box (thin along y) would stretch it down its height.
    """
    t = 0.05  # the boxes' half thickness: the faces lie on their inner surfaces
    faces = [("back", (cx, wall - t, wall), "1 0 0 0 0 1"),
             ("left", (cx - wall * 1.5 + t, 0, wall), "0 1 0 0 0 1"),
             ("right", (cx + wall * 1.5 - t, 0, wall), "0 -1 0 0 0 1")]
    return "\n    ".join(
        f'<geom name="face_{name}" type="plane" pos="{_vec(p)}" xyaxes="{axes}" size="{wall * 4:.4g} {wall:.4g} 1" '
        'material="wall" contype="0" conaffinity="0"/>'
        for name, p, axes in faces
    )


def build_mjcf(cfg: SimConfig, scene: Scene) -> tuple[str, dict[str, bytes]]:
    """The MJCF model of a scene and its texture assets."""
    cam = scene.camera
    pos, right, up = _camera_pose(cam)
    wall = max(3.0, 2.0 * cam["stack_height"])  # room behind the stack for objects to fall
    cx = cam["lookat_x"]
    assets = {
        "floor.png": encode_png(make_texture(scene.look["floor"])),
        "wall.png": encode_png(make_texture(scene.look["wall"])),
    }
    white = [1.0, 1.0, 1.0]  # easy's lights carry no colour
    amb = scene.look["ambient"] * np.array(scene.look.get("ambient_colour", white))
    lights = "\n".join(
        f'<light directional="true" castshadow="{str(li["shadow"]).lower()}" pos="0 0 20" dir="{_vec(li["dir"])}" '
        f'diffuse="{_vec(li["diffuse"] * np.array(li.get("colour", white)))}" specular="0.1 0.1 0.1"/>'
        for li in scene.look["lights"]
    )
    easy = cfg.look == "easy"
    hidden, faces = ("", "") if easy else (' group="3"', _wall_faces(cx, wall))

    bodies = []
    for i, o in enumerate(scene.objects, start=1):
        half_yaw = o.yaw / 2
        quat = [math.cos(half_yaw), 0, 0, math.sin(half_yaw)]
        if o.shape == "cuboid":
            geom = f'type="box" size="{_vec(np.array(o.dims) / 2)}"'
        elif o.shape == "cylinder":
            geom = f'type="cylinder" size="{_vec([o.dims[0] / 2, o.dims[1] / 2])}"'
        elif o.shape == "lying_cylinder":
            geom = f'type="cylinder" size="{_vec([o.dims[0] / 2, o.dims[1] / 2])}" euler="90 0 0"'
        else:
            geom = f'type="sphere" size="{o.dims[0] / 2:.6g}"'
        rgba = _vec([*COLORS[o.color], 1.0])
        bodies.append(
            f'<body name="obj{i}" pos="{_vec(o.pos)}" quat="{_vec(quat)}"><freejoint/>'
            f'<geom name="obj{i}" {geom} rgba="{rgba}" material="object" condim="6" friction="1 0.005 0.002"/></body>'
        )
    xml = f"""<mujoco model="shapestacks">
  <option timestep="{cfg.timestep}" solver="Newton" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="{cfg.size}" offheight="{cfg.size}"/>
    <quality shadowsize="2048"/>
    <headlight active="1" ambient="{_vec(amb)}" diffuse="0 0 0" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="floor" type="2d" file="floor.png"/>
    <texture name="wall" type="2d" file="wall.png"/>
    <material name="floor" texture="floor" {_surface(scene.look["floor"], 6 if easy else None)} reflectance="0"/>
    <material name="wall" texture="wall" {_surface(scene.look["wall"], 3 if easy else None)} reflectance="0"/>
    <material name="object" specular="0.3" shininess="0.3"/>
  </asset>
  <worldbody>
    {lights}
    <geom name="floor" type="plane" size="{wall * 4:.4g} {wall * 4:.4g} 0.1" material="floor"/>
    <geom name="wall_back" type="box" pos="{cx:.4g} {wall:.4g} {wall:.4g}" size="{wall * 4:.4g} 0.05 {wall:.4g}" material="wall"{hidden}/>
    <geom name="wall_left" type="box" pos="{cx - wall * 1.5:.4g} 0 {wall:.4g}" size="0.05 {wall * 4:.4g} {wall:.4g}" material="wall"{hidden}/>
    <geom name="wall_right" type="box" pos="{cx + wall * 1.5:.4g} 0 {wall:.4g}" size="0.05 {wall * 4:.4g} {wall:.4g}" material="wall"{hidden}/>
    {faces}
    <camera name="cam" pos="{_vec(pos)}" xyaxes="{_vec(right)} {_vec(up)}" fovy="{cam['fovy']}"/>
    {chr(10).join(bodies)}
  </worldbody>
</mujoco>"""
    return xml, assets


# ---------------------------------------------------------------- rendering


def project(points: np.ndarray, cam_pos: np.ndarray, cam_mat: np.ndarray, fovy: float, size: int) -> np.ndarray:
    """Pixel coordinates (x right, y down) of world points seen by a MuJoCo camera."""
    rel = (points - cam_pos) @ cam_mat  # columns of cam_mat are the camera axes in world
    f = size / 2 / math.tan(math.radians(fovy) / 2)
    depth = -rel[:, 2]
    return np.stack([size / 2 + f * rel[:, 0] / depth, size / 2 - f * rel[:, 1] / depth], axis=1)


@dataclass
class Simulation:
    """A scene loaded into MuJoCo with a renderer for its camera."""

    cfg: SimConfig
    scene: Scene

    def __post_init__(self) -> None:
        xml, assets = build_mjcf(self.cfg, self.scene)
        self.model = mujoco.MjModel.from_xml_string(xml, assets)
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, self.cfg.size, self.cfg.size)
        n = len(self.scene.objects)
        self.geom_ids = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, f"obj{i}") for i in range(1, n + 1)]
        self.body_ids = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, f"obj{i}") for i in range(1, n + 1)]
        self.cam_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, "cam")
        self.face_ids = {mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, f"face_{w}")
                         for w in ("back", "left", "right")} - {-1}
        mujoco.mj_forward(self.model, self.data)

    def update_scene(self) -> None:
        """The renderer's scene from the camera, with the wall faces (randomised looks) as shadowless decoration."""
        self.renderer.update_scene(self.data, camera=self.cam_id)
        if not self.face_ids:
            return
        scene = self.renderer.scene
        for i in range(scene.ngeom):
            g = scene.geoms[i]
            if g.objtype == mujoco.mjtObj.mjOBJ_GEOM and g.objid in self.face_ids:
                g.category = mujoco.mjtCatBit.mjCAT_DECOR

    def step_frame(self) -> None:
        mujoco.mj_step(self.model, self.data, nstep=self.cfg.steps_per_frame)

    def move_camera(self, frame: int) -> None:
        """The camera where it is at video frame ``frame`` (a moving camera; a still one stays put)."""
        if self.scene.camera.get("motion", "none") == "none" or frame == 0:
            return  # frame 0's pose is the model's own (a quaternion round trip would move it by float noise)
        pos, right, up = _camera_pose(self.scene.camera, frame)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.column_stack([right, up, np.cross(right, up)]).flatten())
        self.model.cam_pos[self.cam_id] = pos
        self.model.cam_quat[self.cam_id] = quat
        mujoco.mj_camlight(self.model, self.data)  # cam_xpos / cam_xmat, which rendering and projection read

    def render_rgb(self) -> np.ndarray:
        self.update_scene()
        return self.renderer.render().copy()

    def render_ids(self) -> np.ndarray:
        """Per pixel, the index (0-based) of the visible object, -1 for background."""
        self.renderer.enable_segmentation_rendering()
        try:
            self.update_scene()
            seg = self.renderer.render()
        finally:
            self.renderer.disable_segmentation_rendering()
        out = np.full(seg.shape[:2], -1, dtype=np.int16)
        is_geom = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
        for k, gid in enumerate(self.geom_ids):
            out[is_geom & (seg[..., 0] == gid)] = k
        return out

    def frame_truth(self, ids: np.ndarray) -> list[dict[str, Any]]:
        """Ground truth of every object in the current state (visible mask, box, centre, pose)."""
        d = self.data
        centres = project(
            d.xpos[self.body_ids], d.cam_xpos[self.cam_id], d.cam_xmat[self.cam_id].reshape(3, 3),
            self.scene.camera["fovy"], self.cfg.size,
        )
        out = []
        for k, bid in enumerate(self.body_ids):
            mask = ids == k
            box = store.mask_box(mask)
            out.append({
                "id": k + 1,
                "visible": box is not None,
                "box": box,
                "mask": store.encode_mask(mask),
                "area": int(mask.sum()),
                "center": [round(float(c), 3) for c in centres[k]],
                "position": [round(float(x), 5) for x in d.xpos[bid]],
                "quaternion": [round(float(x), 5) for x in d.xquat[bid]],
            })
        return out

    def close(self) -> None:
        self.renderer.close()


def simulate_video(cfg: SimConfig, index: int, with_truth: bool = True):
    """Frames (list of RGB arrays) and per-frame ground truth of video ``index``."""
    scene = sample_scene(cfg, index)
    sim = Simulation(cfg, scene)
    frames, truth = [], []
    try:
        for t in range(cfg.frames):
            if t > 0:
                sim.step_frame()
            sim.move_camera(t)
            frames.append(sim.render_rgb())
            if with_truth:
                truth.append(sim.frame_truth(sim.render_ids()))
    finally:
        sim.close()
    return scene, frames, truth


def scene_meta(cfg: SimConfig, scene: Scene, index: int, split: str) -> dict[str, Any]:
    return {
        "split": split,
        "source": "simulate",
        "kind": "simulated",
        "index": index,
        "seed": scene.seed,
        "fps": 1.0 / (cfg.timestep * cfg.steps_per_frame),
        "shapes": cfg.shapes,
        "look": cfg.look,
        "look_version": LOOK_VERSION[cfg.look],
        "violation": scene.violation,
        "level": scene.level,
        "camera": scene.camera,
        "lighting": scene.look,
    }


def _render_one(args: tuple[SimConfig, int, str, str]) -> tuple[str, int]:
    cfg, index, split, out = args
    scene, frames, truth = simulate_video(cfg, index)
    gt = {
        "objects": [
            {"id": i, "shape": o.shape, "color": o.color, "dims": list(o.dims), "initial_position": o.pos}
            for i, o in enumerate(scene.objects, start=1)
        ],
        "frames": truth,
    }
    name = scene_name(cfg, scene, index)
    store.write_video(Path(out), name, frames, scene_meta(cfg, scene, index, split), gt)
    return name, len(frames)


_FIXED_KEYS = ("frames", "size", "min_height", "max_height", "shapes", "look", "stable_fraction",
               "vpsf_fraction", "unique_colors", "timestep", "steps_per_frame", "fovy", "elevation",
               "camera_motion", "camera_speed", "seed", "splits", "videos")


# What a look renders, versioned: the same settings render other pictures after a change
# (hard gained its photographic textures, lights and cameras in version 2), and a resumed
# folder must not mix the two. easy is unchanged since version 1.
LOOK_VERSION = {"easy": 1, "hard": 2, "unseen": 2}


def _check_same_run(out: Path, cfg: SimConfig) -> None:
    """Refuse to resume into a folder simulated with other settings (its videos would not match)."""
    path = out / "simulate.yaml"
    if not path.is_file():
        return
    made = next((d / "video.json" for d in sorted((out / "videos").glob("*")) if (d / "video.json").is_file()), None)
    if made is not None:
        version = read_json(made).get("look_version", 1)
        if version != LOOK_VERSION[cfg.look]:
            raise ValueError(f"{made}: {out} holds videos of look version {version}, and this opa renders the "
                             f"{cfg.look} look as version {LOOK_VERSION[cfg.look]}; use a new output folder")
    old = config_lib.to_dict(config_lib.load(SimConfig, path))
    new = config_lib.to_dict(cfg)
    diff = [k for k in _FIXED_KEYS if old[k] != new[k]]
    if diff:
        raise ValueError(
            f"{path}: {out} was simulated with other settings ({', '.join(f'{k}: {old[k]} -> {new[k]}' for k in diff)}); "
            "use a new output folder"
        )


def simulate(cfg: SimConfig, out: str | Path, log=print) -> dict[str, Any]:
    """Render the videos of ``cfg`` (or of its shard) into the dataset folder ``out``.

    Resumable: finished videos are skipped. Returns counts and the frame rate.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_same_run(out, cfg)
    store.claim(out, "simulate", (cfg.size, cfg.size))
    config_lib.save(cfg, out / "simulate.yaml")
    removed = store.clean_partial(out)
    if removed:
        log(f"{out}: removed {removed} partial video folder(s) from an interrupted run")

    shard_i, shard_n = parse_shard(cfg.shard)
    splits = store.assign_splits(cfg.videos, store.parse_splits(cfg.splits), cfg.seed)
    todo, done = [], 0
    for index in range(shard_i, cfg.videos, shard_n):
        name = scene_name(cfg, sample_scene(cfg, index), index)
        if store.is_complete(out, name):
            done += 1
        else:
            todo.append((cfg, index, splits[index], str(out)))
    if done:
        log(f"{out}: {done} video(s) already complete, {len(todo)} to render")

    start, frames = time.perf_counter(), 0
    bar = tqdm(total=len(todo), unit="video", desc="simulate", disable=None)
    try:
        if cfg.workers > 1 and len(todo) > 1:
            # spawn, not fork: each worker opens its own GL context.
            with mp.get_context("spawn").Pool(cfg.workers) as pool:
                for _, n in pool.imap_unordered(_render_one, todo):
                    frames += n
                    bar.update(1)
                    bar.set_postfix(fps=f"{frames / (time.perf_counter() - start):.1f}")
        else:
            for item in todo:
                _, n = _render_one(item)
                frames += n
                bar.update(1)
                bar.set_postfix(fps=f"{frames / (time.perf_counter() - start):.1f}")
    finally:
        bar.close()
        store.write_manifest(out, source="simulate")
    elapsed = time.perf_counter() - start
    return {"rendered": len(todo), "skipped": done, "frames": frames, "seconds": elapsed,
            "fps": frames / elapsed if elapsed > 0 else 0.0}
