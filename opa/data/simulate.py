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

import math
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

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

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from opa import config as config_lib  # noqa: E402
from opa.config import option  # noqa: E402
from opa.data import store  # noqa: E402
from opa.io import encode_png  # noqa: E402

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
    look: Literal["easy", "hard"] = option("easy", "easy: fixed textures and light; hard: randomised per video, camera jitter")
    stable_fraction: float = option(0.0, "share of stacks built without a violation (they stay up)")
    vpsf_fraction: float = option(0.5, "in ccs scenes, share of unstable stacks that fail by a non-flat support")
    unique_colors: bool = option(True, "every object of a stack a different colour")
    timestep: float = option(0.003, "physics timestep in seconds")
    steps_per_frame: int = option(42, "physics steps between frames")
    fovy: float = option(45.0, "camera vertical field of view in degrees")
    elevation: float = option(15.0, "camera looks down at this many degrees")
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


def _sample_look(rng: np.random.Generator, look: str) -> dict[str, Any]:
    """Floor/wall textures and lights: fixed for "easy", randomised for "hard"."""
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

    def tex() -> dict[str, Any]:
        # Muted colours: a grey level with a slight tint, so objects' pure colours stand out.
        base = np.clip(rng.uniform(0.2, 0.8) + rng.uniform(-0.12, 0.12, 3), 0, 1)
        other = np.clip(base * rng.uniform(0.6, 1.1) + rng.uniform(-0.06, 0.06, 3), 0, 1)
        return {
            "kind": str(rng.choice(["tiles", "noise", "stripes", "gradient"])),
            "rgb1": [float(x) for x in base],
            "rgb2": [float(x) for x in other],
            "tiles": int(rng.integers(3, 12)),
            "seed": int(rng.integers(2**31)),
        }

    lights = []
    for i in range(5):
        d = [float(rng.uniform(-1, 1)), float(rng.uniform(-0.2, 1)), float(-rng.uniform(0.3, 1.0))]
        lights.append({"dir": d, "diffuse": float(rng.uniform(0.1, 0.5)), "shadow": i == 0})
    return {"floor": tex(), "wall": tex(), "lights": lights, "ambient": float(rng.uniform(0.15, 0.35))}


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

    height = z
    jitter = cfg.look == "hard"
    camera = {
        "fovy": cfg.fovy,
        "elevation": cfg.elevation + (float(rng.uniform(-3, 3)) if jitter else 0.0),
        "azimuth": float(rng.uniform(-5, 5)) if jitter else 0.0,
        # Distance at which the stack's height spans the middle half of the image
        # (short stacks framed as if 2 units tall, so one block is at most about a
        # third of the image wide). A middle third made blocks of tall stacks ~9 px
        # at 112, too small for flow and detection; falling blocks mostly stay in view.
        "distance": FRAMING * max(height, 2.0) / math.tan(math.radians(cfg.fovy) / 2)
        * (float(rng.uniform(0.95, 1.05)) if jitter else 1.0),
        "lookat_x": float(np.mean([o.pos[0] for o in objs])) + (float(rng.uniform(-0.05, 0.05)) * height if jitter else 0.0),
        "lookat_y": float(np.mean([o.pos[1] for o in objs])),
        "lookat_z": height / 2 + (float(rng.uniform(-0.05, 0.05)) * height if jitter else 0.0),
        "stack_height": height,
    }
    return Scene(seed=seed, objects=objs, violation=violation, level=level, camera=camera, look=_sample_look(rng, cfg.look))


def scene_name(cfg: SimConfig, scene: Scene, index: int) -> str:
    """ShapeStacks-like name: ``blocks-easy-h=3-vcom=1-vpsf=0-v=00006``."""
    vcom = scene.level if scene.violation == "vcom" else 0
    vpsf = scene.level if scene.violation == "vpsf" else 0
    return f"{cfg.shapes}-{cfg.look}-h={len(scene.objects)}-vcom={vcom}-vpsf={vpsf}-v={index:05d}"


# ---------------------------------------------------------------- textures and MJCF


def make_texture(spec: dict[str, Any], size: int = 256) -> np.ndarray:
    """A procedural RGB texture (tiles, noise, stripes, gradient); no image files shipped."""
    rng = np.random.default_rng(spec["seed"])
    a, b = np.array(spec["rgb1"]), np.array(spec["rgb2"])
    yy, xx = np.mgrid[0:size, 0:size] / size
    n = spec["tiles"]
    kind = spec["kind"]
    if kind == "tiles":
        t = ((np.floor(xx * n) + np.floor(yy * n)) % 2)[..., None]
        grout = ((np.mod(xx * n, 1) < 0.04) | (np.mod(yy * n, 1) < 0.04))[..., None]
        img = a * (1 - t) + b * t
        img = np.where(grout, 0.8 * np.minimum(a, b), img)
    elif kind == "stripes":
        t = (0.5 + 0.5 * np.sin(2 * math.pi * (xx * n + 0.3 * np.sin(2 * math.pi * yy * 2))))[..., None]
        img = a * (1 - t) + b * t
    elif kind == "gradient":
        t = yy[..., None]
        img = a * (1 - t) + b * t
    else:  # noise: a few octaves of smoothed random fields, tileable by wrapping
        t = np.zeros((size, size))
        for octave in range(4):
            cells = 4 * 2**octave
            grid = rng.uniform(size=(cells, cells))
            up = np.kron(grid, np.ones((size // cells, size // cells)))
            t += up / 2**octave
        t = (t - t.min()) / (np.ptp(t) + 1e-9)
        img = a * (1 - t[..., None]) + b * t[..., None]
    img = img + rng.normal(0, 0.015, img.shape)  # a little grain, so surfaces are not flat colour
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def _vec(v: Any) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _camera_pose(cam: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera position and its right/up axes (MuJoCo cameras look along -z)."""
    el, az = math.radians(cam["elevation"]), math.radians(cam["azimuth"])
    look = np.array([cam["lookat_x"], cam["lookat_y"], cam["lookat_z"]])
    back = np.array([-math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])
    pos = look + cam["distance"] * back
    fwd = -back
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return pos, right, up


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
    amb = scene.look["ambient"]
    lights = "\n".join(
        f'<light directional="true" castshadow="{str(li["shadow"]).lower()}" pos="0 0 20" dir="{_vec(li["dir"])}" '
        f'diffuse="{_vec([li["diffuse"]] * 3)}" specular="0.1 0.1 0.1"/>'
        for li in scene.look["lights"]
    )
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
    <headlight active="1" ambient="{_vec([amb] * 3)}" diffuse="0 0 0" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="floor" type="2d" file="floor.png"/>
    <texture name="wall" type="2d" file="wall.png"/>
    <material name="floor" texture="floor" texrepeat="6 6" reflectance="0"/>
    <material name="wall" texture="wall" texrepeat="3 3" reflectance="0"/>
    <material name="object" specular="0.3" shininess="0.3"/>
  </asset>
  <worldbody>
    {lights}
    <geom name="floor" type="plane" size="{wall * 4:.4g} {wall * 4:.4g} 0.1" material="floor"/>
    <geom name="wall_back" type="box" pos="{cx:.4g} {wall:.4g} {wall:.4g}" size="{wall * 4:.4g} 0.05 {wall:.4g}" material="wall"/>
    <geom name="wall_left" type="box" pos="{cx - wall * 1.5:.4g} 0 {wall:.4g}" size="0.05 {wall * 4:.4g} {wall:.4g}" material="wall"/>
    <geom name="wall_right" type="box" pos="{cx + wall * 1.5:.4g} 0 {wall:.4g}" size="0.05 {wall * 4:.4g} {wall:.4g}" material="wall"/>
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
        mujoco.mj_forward(self.model, self.data)

    def step_frame(self) -> None:
        mujoco.mj_step(self.model, self.data, nstep=self.cfg.steps_per_frame)

    def render_rgb(self) -> np.ndarray:
        self.renderer.update_scene(self.data, camera=self.cam_id)
        return self.renderer.render().copy()

    def render_ids(self) -> np.ndarray:
        """Per pixel, the index (0-based) of the visible object, -1 for background."""
        self.renderer.enable_segmentation_rendering()
        try:
            self.renderer.update_scene(self.data, camera=self.cam_id)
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
               "seed", "splits", "videos")


def _check_same_run(out: Path, cfg: SimConfig) -> None:
    """Refuse to resume into a folder simulated with other settings (its videos would not match)."""
    path = out / "simulate.yaml"
    if not path.is_file():
        return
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
