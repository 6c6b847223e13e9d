"""Scene sampling: the objects of a stack, its violation, their poses and the camera, per video seed.

Nothing here runs physics; ``sample_scene`` draws everything random about one
video from its own seed, so one video can be regenerated alone.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from opa.data.sim.looks import LOOKS, _sample_look

if TYPE_CHECKING:
    from opa.data.sim.simulate import SimConfig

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
SHAKE_WAVES = 6  # sinusoids summed per axis of a hand-held camera's shake
# Their frequencies, cycles per frame: from a slow sway to a tremor near 3 Hz at 8 fps, below the
# frame rate's Nyquist limit (0.5), so the shake reads as jitter rather than flicker.
SHAKE_CYCLES = (0.02, 0.35)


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


def _sample_shake(rng: np.random.Generator, degrees: float) -> dict[str, Any]:
    """Band-limited noise of a hand-held camera's yaw, pitch and roll: random sinusoids per axis.

    A sum of sinusoids, unlike a random walk, is defined at any real time
    (motion blur renders between frames, and before frame 0) and stays near
    the framing however long the video. ``mjcf._shake_angles`` evaluates it.
    """
    lo, hi = SHAKE_CYCLES
    waves = {axis: [[float(rng.uniform(lo, hi)), float(rng.uniform(0, 2 * math.pi))] for _ in range(SHAKE_WAVES)]
             for axis in ("yaw", "pitch", "roll")}
    return {"degrees": degrees, **waves}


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
    if cfg.camera_shake > 0:
        # Its own stream too, so shaking leaves the stack, look and pan direction of the seed as they were.
        camera["shake"] = _sample_shake(np.random.default_rng([seed, 2]), cfg.camera_shake)
    return Scene(seed=seed, objects=objs, violation=violation, level=level, camera=camera, look=_sample_look(rng, cfg.look))


def scene_name(cfg: SimConfig, scene: Scene, index: int) -> str:
    """ShapeStacks-like name: ``blocks-easy-h=3-vcom=1-vpsf=0-v=00006``."""
    vcom = scene.level if scene.violation == "vcom" else 0
    vpsf = scene.level if scene.violation == "vpsf" else 0
    return f"{cfg.shapes}-{cfg.look}-h={len(scene.objects)}-vcom={vcom}-vpsf={vpsf}-v={index:05d}"
