"""ShapeStacks-style falling block stacks, simulated and rendered with MuJoCo.

After Groth et al. (ShapeStacks) as used by CVP and OPA: a stack of 2-6
objects (cuboids, or cuboids, cylinders and spheres), made unstable by a
centre-of-mass violation at one level ("vcom=k": the centre of mass of what
rests on object k lies 0.05 outside k's top face) or, in mixed-shape scenes,
by a non-flat support ("vpsf=k": object k is a sphere or lying cylinder).
Physics timestep 0.003 s, a frame every 42 steps, 32 frames.

Ground truth per frame (segmentation rendering and camera projection) is kept
beside the frames for evaluation; OPA itself never trains on it.

This module holds the settings (``SimConfig``), the MuJoCo simulation and
rendering loop, the dataset writer and ``simulate``; the scene sampling is in
scene.py, the looks in looks.py, the texture painters in textures.py and the
MJCF text in mjcf.py.
"""
from __future__ import annotations

import math
import multiprocessing as mp
import os
import time
from dataclasses import dataclass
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
from opa.data.sim.mjcf import _camera_pose, build_mjcf  # noqa: E402
from opa.data.sim.scene import COLORS, Scene, sample_scene, scene_name  # noqa: E402
from opa.io import read_json  # noqa: E402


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
    camera_shake: float = option(0.0, "hand-held shake: standard deviation in degrees of a smooth random jitter of "
                                      "the camera's yaw, pitch and roll, drawn per video (0.3: about 1 px at 112 px); "
                                      "0: off")
    motion_blur: int = option(1, "each frame is the mean of this many renders at even times from just after the "
                                 "previous frame to this one, physics and camera both moving (at most "
                                 "steps_per_frame); 1: off")
    sensor_noise: float = option(0.0, "standard deviation of Gaussian noise, in 0-255 intensity units, added to "
                                      "every stored RGB value, drawn per video; 0: off")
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
        if not (math.isfinite(self.camera_shake) and self.camera_shake >= 0):
            raise ValueError(f"camera_shake is degrees of jitter, >= 0 (0: off), got {self.camera_shake}")
        if isinstance(self.motion_blur, bool) or not isinstance(self.motion_blur, int) \
                or not 1 <= self.motion_blur <= self.steps_per_frame:
            raise ValueError(f"motion_blur is a whole number of renders per frame from 1 (off) to steps_per_frame "
                             f"({self.steps_per_frame}, renders lie on physics steps), got {self.motion_blur!r}")
        if not (math.isfinite(self.sensor_noise) and self.sensor_noise >= 0):
            raise ValueError(f"sensor_noise is a standard deviation in 0-255 units, >= 0 (0: off), got "
                             f"{self.sensor_noise}")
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
        # Frame 0's camera, to come back to after motion blur rendered it at earlier times.
        self._start_pose = self.model.cam_pos[self.cam_id].copy(), self.model.cam_quat[self.cam_id].copy()
        self._moved = False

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

    def step_frame(self, steps: int | None = None) -> None:
        mujoco.mj_step(self.model, self.data, nstep=self.cfg.steps_per_frame if steps is None else steps)

    def move_camera(self, frame: float) -> None:
        """The camera where it is at video time ``frame``, in frames (moving or shaking; a still one stays put)."""
        cam = self.scene.camera
        if cam.get("motion", "none") == "none" and "shake" not in cam:
            return
        if frame == 0:
            if not self._moved:
                return  # frame 0's pose is the model's own (a quaternion round trip would move it by float noise)
            pos, quat = self._start_pose
        else:
            pos, right, up = _camera_pose(cam, frame)
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, np.column_stack([right, up, np.cross(right, up)]).flatten())
        self._moved = frame != 0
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


def _expose(renders: list[np.ndarray], noise: float, rng: np.random.Generator | None) -> np.ndarray:
    """A stored frame from its sub-frame renders: their mean (motion blur) plus Gaussian sensor noise, in uint8."""
    if len(renders) == 1 and rng is None:
        return renders[0]  # off: the render itself, bit for bit
    img = np.mean(renders, axis=0)
    if rng is not None:
        img = img + rng.normal(0.0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def simulate_video(cfg: SimConfig, index: int, with_truth: bool = True):
    """Frames (list of RGB arrays) and per-frame ground truth of video ``index``.

    Motion blur (``motion_blur`` n > 1) is rendered, not approximated: the
    physics steps from frame t-1 to t are taken in n parts, and frame t is the
    mean of the renders after each part, the camera moved to each part's time
    (t - (n-1)/n, ..., t). Frame 0 has no physics before it, so its renders
    show the stack as it starts, at rest, and only the camera's path moves.
    Sensor noise is added to that mean, from the video's own stream. Ground
    truth is the segmentation of time t itself, from the same (moved, shaken)
    camera: sharp and noise-free, as the stored frame's geometry is.
    """
    scene = sample_scene(cfg, index)
    sim = Simulation(cfg, scene)
    n = cfg.motion_blur
    ends = [round(k * cfg.steps_per_frame / n) for k in range(n + 1)]  # physics steps done after each part
    rng = np.random.default_rng([scene.seed, 3]) if cfg.sensor_noise > 0 else None
    frames, truth = [], []
    try:
        for t in range(cfg.frames):
            renders = []
            for k in range(1, n + 1):
                if t > 0:
                    sim.step_frame(ends[k] - ends[k - 1])
                sim.move_camera(t if k == n else t - (n - k) / n)
                renders.append(sim.render_rgb())
            frames.append(_expose(renders, cfg.sensor_noise, rng))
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
               "camera_motion", "camera_speed", "camera_shake", "motion_blur", "sensor_noise", "seed", "splits",
               "videos")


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
