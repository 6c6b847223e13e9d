"""The MuJoCo model (MJCF text) of a scene: camera pose, lights, floor, walls, objects and texture assets."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from opa.data.sim.scene import COLORS, Scene
from opa.data.sim.textures import make_texture
from opa.io import encode_png

if TYPE_CHECKING:
    from opa.data.sim.simulate import SimConfig


def _vec(v: Any) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _shake_angles(shake: dict[str, Any], frame: float) -> tuple[float, float, float]:
    """Yaw, pitch and roll (radians) of a hand-held camera's shake at video time ``frame`` (in frames).

    Each axis sums ``SHAKE_WAVES`` unit sinusoids scaled so that its standard
    deviation over time is ``shake["degrees"]``.
    """
    def axis(waves: list[list[float]]) -> float:
        amp = shake["degrees"] * math.sqrt(2 / len(waves))  # a sinusoid of amplitude a has variance a^2 / 2
        return math.radians(amp * sum(math.sin(2 * math.pi * f * frame + phase) for f, phase in waves))

    return axis(shake["yaw"]), axis(shake["pitch"]), axis(shake["roll"])


def _rotation(axis: int, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def _camera_pose(cam: dict[str, Any], frame: float = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera position and its right/up axes (MuJoCo cameras look along -z) at video time ``frame`` (in frames).

    A panning camera (``cam["motion"]``) turns ``speed`` degrees a frame about the vertical through its
    position; a dollying one moves ``speed`` per cent of its distance a frame along its view (positive: closer).
    A shaking one (``cam["shake"]``) then turns about its own axes by ``_shake_angles``: the hand turns the
    camera about where it is, which moves the image far more than a hand's few millimetres of travel would.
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
    if "shake" in cam:
        yaw, pitch, roll = _shake_angles(cam["shake"], frame)
        axes = np.column_stack([right, up, -fwd]) @ _rotation(1, yaw) @ _rotation(0, pitch) @ _rotation(2, roll)
        right, up = axes[:, 0], axes[:, 1]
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
