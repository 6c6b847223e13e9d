"""opa simulate: stacks fall, ground truth matches the pixels, runs repeat and resume."""
from __future__ import annotations

import copy
import dataclasses
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from opa.cli import main
from opa.data.sim import looks, scene as scene_lib, simulate as sim, textures
from opa.data.sim.scene import COLORS
from opa.data.sim.simulate import SimConfig, simulate
from opa.data.store import Store, decode_mask, mask_box

from conftest import TINY


def _quiet(msg: str) -> None:
    pass


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted((root / "videos").rglob("*")) if p.is_file()}


def test_stacks_fall(tiny_sim):
    st = Store(tiny_sim)
    for rec in st.videos():
        gt = st.ground_truth(rec.name)
        first = np.array([o["position"] for o in gt["frames"][0]])
        last = np.array([o["position"] for o in gt["frames"][-1]])
        moved = np.linalg.norm(last - first, axis=1)
        # The top object of a violated stack falls by more than a block's size (>= 0.5).
        assert moved.max() > 0.5, (rec.name, moved)
        # And the pixels change where the objects were.
        f0, f1 = st.read_frame(rec.name, 0), st.read_frame(rec.name, rec.num_frames - 1)
        assert np.abs(f0.astype(int) - f1.astype(int)).mean() > 1.0


def test_stable_stacks_stay_up(tmp_path):
    cfg = SimConfig(**{**TINY, "videos": 3, "stable_fraction": 1.0})
    simulate(cfg, tmp_path, log=_quiet)
    st = Store(tmp_path)
    for rec in st.videos():
        assert "vcom=0-vpsf=0" in rec.name
        gt = st.ground_truth(rec.name)
        first = np.array([o["position"] for o in gt["frames"][0]])
        last = np.array([o["position"] for o in gt["frames"][-1]])
        assert np.linalg.norm(last - first, axis=1).max() < 0.05


def _nearest_colour(rgb: np.ndarray) -> str:
    """The palette colour closest in hue to a shaded mean colour."""
    rgb = rgb / max(rgb.max(), 1e-6)
    return min(COLORS, key=lambda c: np.sum((rgb - np.array(COLORS[c])) ** 2))


def test_masks_and_boxes_match_object_colours(tiny_sim):
    st = Store(tiny_sim)
    checked = 0
    for rec in st.videos():
        gt = st.ground_truth(rec.name)
        colour = {o["id"]: o["color"] for o in gt["objects"]}
        for t in (0, rec.num_frames - 1):
            frame = st.read_frame(rec.name, t).astype(float)
            union = np.zeros(frame.shape[:2], bool)
            for obj in gt["frames"][t]:
                mask = decode_mask(obj["mask"])
                assert mask.shape == frame.shape[:2]
                assert not (union & mask).any(), "visible masks must not overlap"
                union |= mask
                assert obj["visible"] == bool(mask.any())
                assert obj["box"] == mask_box(mask)
                if mask.sum() < 15:
                    continue
                assert _nearest_colour(frame[mask].mean(0)) == colour[obj["id"]], (rec.name, t, obj["id"])
                x0, y0, x1, y1 = obj["box"]
                cx, cy = obj["center"]
                # The projected 3-D centre lies inside (or right at) the visible box.
                assert x0 - 3 <= cx <= x1 + 3 and y0 - 3 <= cy <= y1 + 3, (rec.name, t, obj)
                checked += 1
            # Saturated object colours appear only inside object masks.
            hsv_sat = frame.max(-1) - frame.min(-1)
            assert (hsv_sat[~union] > 150).mean() < 0.01
    assert checked >= 10


def test_same_seed_same_bytes_and_workers_agree(tmp_path):
    cfg = SimConfig(**{**TINY, "videos": 3})
    simulate(cfg, tmp_path / "a", log=_quiet)
    simulate(SimConfig(**{**TINY, "videos": 3, "workers": 2}), tmp_path / "b", log=_quiet)
    simulate(SimConfig(**{**TINY, "videos": 3, "seed": 4}), tmp_path / "c", log=_quiet)
    a, b, c = (_tree_bytes(tmp_path / x) for x in "abc")
    assert a == b
    assert a != c


def test_one_video_regenerates_identically(tmp_path):
    cfg = SimConfig(**{**TINY, "videos": 3})
    simulate(cfg, tmp_path, log=_quiet)
    before = _tree_bytes(tmp_path)
    victim = sorted((tmp_path / "videos").iterdir())[1]
    others = {p: p.stat().st_mtime_ns for p in (tmp_path / "videos").glob("*/video.json") if p.parent != victim}
    shutil.rmtree(victim)
    result = simulate(cfg, tmp_path, log=_quiet)
    assert result["rendered"] == 1 and result["skipped"] == 2
    assert _tree_bytes(tmp_path) == before
    assert all(p.stat().st_mtime_ns == m for p, m in others.items())


def test_interrupted_run_resumes(tmp_path, monkeypatch):
    cfg = SimConfig(**{**TINY, "videos": 4})
    real = sim._render_one
    calls = []

    def flaky(args):
        calls.append(args[1])
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(args)

    monkeypatch.setattr(sim, "_render_one", flaky)
    with pytest.raises(KeyboardInterrupt):
        simulate(cfg, tmp_path, log=_quiet)
    assert len(Store(tmp_path).videos()) == 2  # the manifest lists what finished
    (tmp_path / "videos" / ".tmp-half-written").mkdir()  # as a killed process would leave
    monkeypatch.setattr(sim, "_render_one", real)
    messages = []
    result = simulate(cfg, tmp_path, log=messages.append)
    assert result == {**result, "rendered": 2, "skipped": 2}
    assert not list((tmp_path / "videos").glob(".tmp-*"))
    assert any("partial" in m for m in messages)
    assert len(Store(tmp_path).videos()) == 4


def test_resume_with_other_settings_is_refused(tmp_path):
    simulate(SimConfig(**{**TINY, "videos": 1}), tmp_path, log=_quiet)
    with pytest.raises(ValueError, match="size: 64 -> 96"):
        simulate(SimConfig(**{**TINY, "videos": 1, "size": 96}), tmp_path, log=_quiet)


def test_resuming_a_folder_of_an_older_hard_look_is_refused(tmp_path):
    """The hard look's settings stayed the same when it gained new textures: the version tells them apart."""
    cfg = SimConfig(**{**TINY, "videos": 2, "look": "hard"})
    simulate(cfg, tmp_path, log=lambda m: None)
    made = sorted((tmp_path / "videos").glob("*/video.json"))[0]
    meta = json.loads(made.read_text())
    del meta["look_version"]  # as the videos of the old hard look were written
    made.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="look version 1"):
        simulate(cfg, tmp_path, log=lambda m: None)


def test_simulated_and_imported_videos_never_mix(tmp_path, capsys):
    from opa.io import write_image

    shot = tmp_path / "shot"
    for t in range(12):
        write_image(shot / f"{t:02d}.png", np.full((32, 32, 3), 10 * t, np.uint8))
    sim_dir = tmp_path / "sim"
    simulate(SimConfig(**{**TINY, "videos": 1}), sim_dir, log=_quiet)
    before = _tree_bytes(sim_dir), (sim_dir / "manifest.json").read_text()
    assert main(["import", str(shot), str(sim_dir)]) == 2
    assert capsys.readouterr().err == (
        f"opa import: error: {sim_dir}: holds 1 video(s) made by opa simulate (64x64 frames); opa import would "
        f"mix imported videos into it: choose another OUT or delete {sim_dir}\n")
    # A folder simulated before the manifest named its producer is recognised by its videos.
    manifest = json.loads(before[1])
    del manifest["producer"]
    (sim_dir / "manifest.json").write_text(json.dumps(manifest))
    assert main(["import", str(shot), str(sim_dir)]) == 2
    assert "made by opa simulate" in capsys.readouterr().err
    assert _tree_bytes(sim_dir) == before[0] and not (sim_dir / "import.yaml").exists()

    imported = tmp_path / "imported"
    assert main(["import", str(shot), str(imported)]) == 0
    settings = [f"{k}={v}" for k, v in {**TINY, "videos": 1, "size": 48}.items()]
    assert main(["simulate", str(imported), *settings]) == 2
    assert f"{imported}: holds 1 video(s) made by opa import (32x32 frames); opa simulate" in capsys.readouterr().err
    assert Store(imported).manifest["frame_size"] == [32, 32] and len(Store(imported).videos()) == 1
    assert not (imported / "simulate.yaml").exists()


def test_shards_together_make_the_whole_dataset(tmp_path, tiny_sim):
    for i in range(2):
        simulate(SimConfig(**{**TINY, "shard": f"{i}/2"}), tmp_path, log=_quiet)
    whole = json.loads((tiny_sim / "manifest.json").read_text())
    sharded = json.loads((tmp_path / "manifest.json").read_text())
    assert sharded["videos"] == whole["videos"]
    assert _tree_bytes(tmp_path) == _tree_bytes(tiny_sim)


def test_splits_recorded_in_manifest(tiny_sim):
    m = json.loads((tiny_sim / "manifest.json").read_text())
    assert m["splits"] == {"train": 3, "val": 1, "test": 1}
    assert m["frame_size"] == [64, 64]
    assert {v["split"] for v in m["videos"]} == {"train", "val", "test"}


def test_mixed_shapes_scene_has_supports_and_violation():
    cfg = SimConfig(shapes="ccs", max_height=6, seed=1)
    shapes, kinds = set(), set()
    for i in range(30):
        scene = scene_lib.sample_scene(cfg, i)
        shapes |= {o.shape for o in scene.objects}
        kinds.add(scene.violation)
        for k, o in enumerate(scene.objects[:-1], start=1):
            # Only a violated non-flat-support level may hold a sphere or lying cylinder.
            if not o.flat_top:
                assert scene.violation == "vpsf" and scene.level == k
    assert shapes == {"cuboid", "cylinder", "lying_cylinder", "sphere"}
    assert kinds == {"vcom", "vpsf"}


def test_vcom_violation_puts_centre_of_mass_outside_support():
    cfg = SimConfig(seed=2)
    for i in range(10):
        scene = scene_lib.sample_scene(cfg, i)
        k = scene.level
        support, above = scene.objects[k - 1], scene.objects[k:]
        m = np.array([o.volume for o in above])
        com = (m[:, None] * np.array([o.pos[:2] for o in above])).sum(0) / m.sum()
        c, s = np.cos(-support.yaw), np.sin(-support.yaw)
        d = com - np.array(support.pos[:2])
        local = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])
        excess = np.abs(local) - np.array(support.dims[:2]) / 2
        assert np.isclose(excess.max(), scene_lib.VCOM_MARGIN, atol=1e-6)


def _drawn(look: str, videos: int = 40) -> dict[str, Any]:
    """What the scenes of a look drew: texture families and every randomised light and camera value."""
    scenes = [scene_lib.sample_scene(SimConfig(look=look, seed=5), i) for i in range(videos)]
    return {
        "families": {s.look[k]["kind"] for s in scenes for k in ("floor", "wall")},
        "warmth": [abs(s.look["key_light"]["warmth"]) for s in scenes],
        # degrees between where the key light comes from and the camera's side
        "key_from": [abs((s.look["key_light"]["azimuth"] + 180) % 360 - 180) for s in scenes],
        "ambient": [s.look["ambient"] for s in scenes],
        "elevation": [s.camera["elevation"] for s in scenes],
        "distance": [s.camera["distance_scale"] for s in scenes],
        "azimuth": [abs(s.camera["azimuth"]) for s in scenes],
    }


def test_unseen_look_draws_nothing_the_hard_look_draws():
    hard, unseen = _drawn("hard"), _drawn("unseen")
    assert hard["families"] == set(looks.LOOKS["hard"].families)
    assert unseen["families"] == set(looks.LOOKS["unseen"].families)
    assert not hard["families"] & unseen["families"]
    assert hard["families"] >= {"marble", "wood", "gravel", "fabric"}
    for key in ("warmth", "key_from", "ambient", "elevation", "distance", "azimuth"):
        assert max(hard[key]) < min(unseen[key]), key


def test_hard_look_varies_textures_lights_and_camera_across_videos(tmp_path):
    drawn = _drawn("hard", videos=12)
    assert len(drawn["families"]) >= 5
    for key in ("warmth", "key_from", "ambient", "elevation", "distance", "azimuth"):
        assert np.std(drawn[key]) > 0, key
    cfg = SimConfig(**{**TINY, "look": "hard", "videos": 4, "frames": 1, "seed": 5})
    simulate(cfg, tmp_path, log=_quiet)
    st = Store(tmp_path)
    backgrounds = []
    for rec in st.videos():
        frame = st.read_frame(rec.name, 0).astype(float)
        objects = np.zeros(frame.shape[:2], bool)
        for o in st.ground_truth(rec.name)["frames"][0]:
            objects |= decode_mask(o["mask"])
        backgrounds.append(frame[~objects].mean(0))
    # Every pair of videos has a visibly different floor and wall (mean RGB apart by > 8 of 255).
    gaps = [np.abs(a - b).max() for i, a in enumerate(backgrounds) for b in backgrounds[i + 1:]]
    assert min(gaps) > 8, gaps


def test_light_tint_shows_in_the_pixels():
    cfg = SimConfig(**{**TINY, "look": "hard", "frames": 1})
    scene = scene_lib.sample_scene(cfg, 0)
    red_over_blue = {}
    for warmth in (-0.8, 0.8):
        look = copy.deepcopy(scene.look)
        colour = [float(x) for x in looks.light_colour(warmth)]
        for light in look["lights"]:
            light["colour"] = colour
        look["ambient_colour"] = colour
        render = sim.Simulation(cfg, dataclasses.replace(scene, look=look))
        frame = render.render_rgb().astype(float)
        render.close()
        red_over_blue[warmth] = frame[..., 0].mean() / frame[..., 2].mean()
    assert red_over_blue[0.8] > 1.2 * red_over_blue[-0.8]


@pytest.mark.parametrize("look", ["hard", "unseen"])
def test_randomised_cameras_keep_the_stack_in_frame(look):
    size = 48
    cfg = SimConfig(**{**TINY, "look": look, "size": size, "frames": 20, "max_height": 6, "seed": 8})
    all_in = []
    for i in range(5):
        _, _, truth = sim.simulate_video(cfg, i)
        # Before it falls, the whole stack is in view: no visible object touches the border.
        for o in truth[0]:
            if o["visible"]:
                x0, y0, x1, y1 = o["box"]
                assert x0 > 0 and y0 > 0 and x1 < size and y1 < size, (look, i, o["id"])
        all_in += [all(0 <= c < size for o in frame for c in o["center"]) for frame in truth]
    # And while it falls, every object's centre stays in the image in most frames.
    assert np.mean(all_in) >= 0.9


def test_randomised_looks_repeat_byte_for_byte_and_name_their_look(tmp_path):
    for look in ("hard", "unseen"):
        cfg = {**TINY, "look": look, "videos": 2, "frames": 3}
        simulate(SimConfig(**cfg), tmp_path / f"{look}-a", log=_quiet)
        simulate(SimConfig(**cfg), tmp_path / f"{look}-b", log=_quiet)
        simulate(SimConfig(**{**cfg, "seed": 4}), tmp_path / f"{look}-c", log=_quiet)
        a, b, c = (_tree_bytes(tmp_path / f"{look}-{x}") for x in "abc")
        assert a == b and a != c
        assert all(Path(name).parts[1].startswith(f"blocks-{look}-h=") for name in a)


def test_same_seed_same_stacks_in_every_look(tmp_path):
    # Only textures, lights and camera differ, so looks can be compared on the same stacks.
    cfg = {**TINY, "videos": 2, "frames": 6}
    trajectories = {}
    for look in ("easy", "hard", "unseen"):
        simulate(SimConfig(**{**cfg, "look": look}), tmp_path / look, log=_quiet)
        st = Store(tmp_path / look)
        trajectories[look] = [[o["position"] for f in st.ground_truth(rec.name)["frames"] for o in f]
                              for rec in sorted(st.videos(), key=lambda r: r.name.split("-v=")[1])]
    assert trajectories["easy"] == trajectories["hard"] == trajectories["unseen"]


def test_textures_repeat_without_a_seam():
    # Floors and walls repeat their texture every `span` units: where copies meet must look
    # like any other place inside one (the gradient, which cannot tile, spans the room instead).
    rng = np.random.default_rng(0)
    # sorted: a set's order follows the hash seed, and with it which draw each kind got (the test was flaky).
    for kind in sorted(set(textures.TEXTURE_FAMILIES) - {"gradient"}):
        img = textures.make_texture(looks._sample_texture(rng, (kind,))).astype(float)
        for axis in (0, 1):
            rows = np.moveaxis(img, axis, 0)
            inside = np.abs(np.diff(rows, axis=0)).mean(axis=(1, 2)).max()
            assert np.abs(rows[0] - rows[-1]).mean() <= 1.25 * inside, (kind, axis)


def test_unseen_preset_config():
    from opa import config as config_lib

    cfg = config_lib.load(SimConfig, Path(__file__).parents[1] / "configs" / "simulate-unseen.yaml")
    assert cfg.look == "unseen" and cfg.shapes == "blocks"


def test_cli_writes_resolved_config_and_inspect_reports(tmp_path, capsys):
    out = tmp_path / "ss"
    assert main(["simulate", str(out), "--videos", "2", "--frames", "6", "--size", "48", "look=hard", "seed=9"]) == 0
    saved = (out / "simulate.yaml").read_text()
    assert "look: hard" in saved and "seed: 9" in saved and "size: 48" in saved
    capsys.readouterr()
    assert main(["inspect", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["videos"] == 2 and info["frame_size"] == [[48, 48]] and info["ground_truth"] is True
    with pytest.raises(SystemExit):
        main(["simulate", str(out), "--videos", "2", "--bogus-key"])


def test_inspect_viz_draws_gifs_with_masks(tiny_sim, tmp_path):
    from PIL import Image

    assert main(["inspect", str(tiny_sim), "--viz", "2", "--viz-out", str(tmp_path)]) == 0
    page = (tmp_path / "index.html").read_text()
    gifs = sorted(tmp_path.glob("*.gif"))
    assert len(gifs) == 2 and all(g.name in page for g in gifs)
    with Image.open(gifs[0]) as im:
        assert im.n_frames == TINY["frames"]
        # Frame beside its overlay: twice as wide as tall.
        assert im.size[0] > 1.9 * im.size[1]


def test_cli_rejects_bad_settings_in_one_line(tmp_path, capsys):
    assert main(["simulate", str(tmp_path), "min_height=5", "max_height=3"]) == 2
    err = capsys.readouterr().err
    assert "min_height" in err and "Traceback" not in err
    assert main(["simulate", str(tmp_path), "colour=red"]) == 2
    assert "unknown key" in capsys.readouterr().err


def test_rendering_then_loading_the_detector_in_one_process(tmp_path):
    # Mesa's EGL followed by a first import of triton (via torchvision.ops) used to segfault.
    import subprocess
    import sys

    code = ("from opa.data.sim.simulate import SimConfig, simulate_video\n"
            "simulate_video(SimConfig(frames=2, size=32), 0)\n"
            "import torchvision.ops, torchvision.models.detection\n"
            "print('alive')\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0 and "alive" in run.stdout, run.stderr[-2000:]


def test_a_panning_camera_slides_the_scene_and_its_ground_truth_across_the_image():
    cfg = SimConfig(**{**TINY, "videos": 1, "frames": 6})
    pan = SimConfig(**{**TINY, "videos": 1, "frames": 6, "camera_motion": "pan", "camera_speed": 1.0})
    scene, still_frames, still_truth = sim.simulate_video(cfg, 0)
    moved_scene, frames, truth = sim.simulate_video(pan, 0)
    assert moved_scene.objects == scene.objects  # the same stack: only the camera differs
    assert np.array_equal(frames[0], still_frames[0])
    sign = np.sign(moved_scene.camera["speed"])
    bottom = min(range(len(scene.objects)), key=lambda i: scene.objects[i].pos[2])  # rests on the floor
    shift = truth[5][bottom]["center"][0] - truth[0][bottom]["center"][0]
    still_shift = still_truth[5][bottom]["center"][0] - still_truth[0][bottom]["center"][0]
    # Turning left (positive speed) moves the scene right in the image; about 1 px a degree at 64 px here.
    assert abs(still_shift) < 0.5 and sign * shift > 3
    box0, box5 = truth[0][bottom]["box"], truth[5][bottom]["box"]
    assert abs((box5[0] + box5[2]) / 2 - (box0[0] + box0[2]) / 2 - shift) < 2  # the masks follow the projection
    assert np.abs(frames[5].astype(float) - still_frames[5]).mean() > 5
    with pytest.raises(ValueError, match="camera_motion"):
        SimConfig(camera_motion="zoom")
    with pytest.raises(ValueError, match="into the stack"):
        SimConfig(camera_motion="dolly", camera_speed=5.0, frames=32)


def test_a_dollying_camera_grows_the_scene_it_moves_towards():
    cfg = SimConfig(**{**TINY, "videos": 1, "frames": 6, "camera_motion": "dolly", "camera_speed": 3.0})
    scene, frames, truth = sim.simulate_video(cfg, 0)
    bottom = min(range(len(scene.objects)), key=lambda i: scene.objects[i].pos[2])
    area0, area5 = truth[0][bottom]["area"], truth[5][bottom]["area"]
    assert (area5 > 1.1 * area0) if scene.camera["speed"] > 0 else (area5 < area0 / 1.1)


# ------------------------------------------------- a test set that behaves like a recording


def _short(**kw: Any) -> SimConfig:
    return SimConfig(**{**TINY, "videos": 1, "frames": 6, **kw})


def test_recording_options_off_render_the_frames_as_before():
    """Shake, blur and noise at their defaults render what one plain render per frame did before they existed."""
    defaults = SimConfig()
    assert (defaults.camera_shake, defaults.motion_blur, defaults.sensor_noise) == (0.0, 1, 0.0)
    for motion in ("none", "pan"):
        cfg = _short(camera_motion=motion, camera_speed=1.0, look="hard")
        scene, frames, truth = sim.simulate_video(cfg, 0)
        assert "shake" not in scene.camera
        render = sim.Simulation(cfg, scene_lib.sample_scene(cfg, 0))
        before, before_truth = [], []
        for t in range(cfg.frames):  # the loop simulate_video ran before the options
            if t > 0:
                render.step_frame()
            render.move_camera(t)
            before.append(render.render_rgb())
            before_truth.append(render.frame_truth(render.render_ids()))
        render.close()
        assert all(np.array_equal(a, b) for a, b in zip(frames, before)), motion
        assert truth == before_truth


def _colour_agreement(frame: np.ndarray, truth: list[dict[str, Any]], colours: list[str]) -> float:
    """Over the objects' masks (15 px or more), the least share of mask pixels whose hue is the object's colour."""
    palette = np.array(list(COLORS.values()))
    rgb = frame.astype(float) / np.maximum(frame.max(-1, keepdims=True), 1e-6)
    nearest = np.argmin(((rgb[:, :, None] - palette) ** 2).sum(-1), -1)
    shares = [(nearest[m] == list(COLORS).index(colours[o["id"] - 1])).mean()
              for o in truth if (m := decode_mask(o["mask"])).sum() >= 15]
    return min(shares)


def test_camera_shake_moves_a_still_scene_and_its_masks_follow():
    still_scene, still, still_truth = sim.simulate_video(_short(stable_fraction=1.0), 0)
    scene, shaken, truth = sim.simulate_video(_short(stable_fraction=1.0, camera_shake=1.0), 0)
    assert scene.objects == still_scene.objects and scene.camera["shake"]["degrees"] == 1.0
    # Nothing falls: the still camera's frames barely change, the shaken one's move every frame.
    assert max(np.abs(still[t].astype(float) - still[0]).mean() for t in range(1, 6)) < 0.5
    assert min(np.abs(shaken[t].astype(float) - shaken[t - 1]).mean() for t in range(1, 6)) > 3
    centres = np.array([[o["center"] for o in f] for f in truth])
    still_centres = np.array([[o["center"] for o in f] for f in still_truth])
    assert np.abs(centres - still_centres).max() > 1  # px at 64 px: the projection moved with the camera
    colours = [o.color for o in scene.objects]
    for t in range(6):
        # The masks lie on the shaken frame's objects; the still camera's masks would not.
        own = _colour_agreement(shaken[t], truth[t], colours)
        assert own > 0.85 and own > _colour_agreement(shaken[t], still_truth[t], colours) + 0.1, t


def test_camera_shake_composes_with_a_pan():
    kw = dict(stable_fraction=1.0, camera_speed=1.0)
    centres = {}
    for motion in ("none", "pan"):
        for shake in (0.0, 1.0):
            _, _, truth = sim.simulate_video(_short(camera_motion=motion, camera_shake=shake, **kw), 0)
            centres[motion, shake] = np.array([[o["center"] for o in f] for f in truth])
    assert np.abs(centres["pan", 0.0] - centres["none", 0.0]).max() > 3
    # The pan's shift and the shake's add up (to a tenth of a pixel or two, the small-angle error).
    shake_alone = centres["none", 1.0] - centres["none", 0.0]
    shake_in_pan = centres["pan", 1.0] - centres["pan", 0.0]
    assert np.abs(shake_alone).max() > 1 and np.abs(shake_in_pan - shake_alone).max() < 0.5
    sim.simulate_video(_short(camera_motion="dolly", camera_speed=2.0, camera_shake=1.0, frames=3), 0)


def test_sensor_noise_repeats_and_has_the_given_sigma():
    scene, clean, clean_truth = sim.simulate_video(_short(), 0)
    _, noisy, truth = sim.simulate_video(_short(sensor_noise=4.0), 0)
    _, again, _ = sim.simulate_video(_short(sensor_noise=4.0), 0)
    _, other_seed, _ = sim.simulate_video(_short(sensor_noise=4.0), 1)
    assert all(np.array_equal(a, b) for a, b in zip(noisy, again))
    assert truth == clean_truth  # ground truth comes from the clean geometry
    diff = np.stack(noisy).astype(float) - np.stack(clean)
    assert abs(diff.std() - 4.0) < 0.4 and abs(diff.mean()) < 0.3
    assert not np.array_equal(noisy[0].astype(int) - clean[0], other_seed[0].astype(int) - clean[0])


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    padded, out = np.pad(mask, r), np.zeros_like(mask)
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            out |= padded[dy:dy + mask.shape[0], dx:dx + mask.shape[1]]
    return out


def test_motion_blur_changes_only_where_things_move():
    _, sharp, sharp_truth = sim.simulate_video(_short(frames=8), 0)
    _, blurred, truth = sim.simulate_video(_short(frames=8, motion_blur=3), 0)
    assert truth == sharp_truth  # the same physics, split into parts; masks of the frame's own time
    assert np.array_equal(blurred[0], sharp[0])  # the stack starts at rest and the camera stands still
    changed = inside = 0
    for t in range(1, 8):
        blur = (blurred[t] != sharp[t]).any(-1)
        moved = _dilate((sharp[t] != sharp[t - 1]).any(-1), 1)
        changed, inside = changed + blur.sum(), inside + (blur & moved).sum()
    assert changed > 200 and inside >= 0.95 * changed


def test_recording_options_reject_bad_values():
    for bad in ({"camera_shake": -0.1}, {"camera_shake": float("nan")}, {"motion_blur": 0},
                {"motion_blur": 43}, {"motion_blur": 2.5}, {"sensor_noise": -1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            SimConfig(**bad)
    SimConfig(motion_blur=42)  # one render per physics step is the most there is


def test_recording_options_are_flags_saved_with_the_data_set(tmp_path, capsys):
    out = tmp_path / "cam"
    args = ["simulate", str(out), "--videos", "1", "--frames", "3", "--size", "32", "--camera-motion", "pan",
            "--camera-shake", "0.3", "--motion-blur", "2", "--sensor-noise", "4"]
    assert main(args) == 0
    saved = (out / "simulate.yaml").read_text()
    assert "camera_shake: 0.3" in saved and "motion_blur: 2" in saved and "sensor_noise: 4" in saved
    meta = json.loads(next((out / "videos").glob("*/video.json")).read_text())
    assert meta["camera"]["shake"]["degrees"] == 0.3
    capsys.readouterr()
    assert main([*args[:-1], "5"]) == 2  # resuming with other noise would mix two kinds of video
    assert "sensor_noise: 4.0 -> 5.0" in capsys.readouterr().err
    assert main(["simulate", str(tmp_path / "bad"), "--motion-blur", "0"]) == 2
    assert "motion_blur" in capsys.readouterr().err
