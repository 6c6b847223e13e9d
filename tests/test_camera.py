"""A moving camera: its motion fitted on the background alone, taken out of the pseudo labels' flow, rendered
by the simulator with ground truth, and carried into OPA's predicted frames."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from opa.motion import camera
from opa.model.dynamics import DynamicsConfig
from opa.model.generator import GeneratorConfig
from opa.model.opa import OPA, ModelConfig
from opa.motion.hulls import frame_hulls, object_flow
from opa.motion.pseudo_labels import PseudoLabelConfig
from opa.segmenter.model import SegmenterConfig


def _homography(dx: float, dy: float, zoom: float = 1.0, size: int = 64) -> np.ndarray:
    c = (size - 1) / 2
    return np.array([[zoom, 0, c - zoom * c + dx], [0, zoom, c - zoom * c + dy], [0, 0, 1.0]])


def test_the_camera_motion_is_fitted_on_the_background_whatever_an_object_does():
    hom = _homography(1.5, -0.75, zoom=1.02)
    flow = camera.motion_field(hom, 64, 64)
    flow[20:36, 24:40] += np.array([0.0, 4.0], np.float32)  # a falling block: an outlier for the fit
    fitted = camera.fit_motion(flow)
    assert camera.corner_shift(np.linalg.inv(fitted) @ hom, 64, 64) < 0.05
    rest = camera.residual_flow(flow, fitted)
    assert np.abs(rest[20:36, 24:40] - [0.0, 4.0]).max() < 0.05  # what moved in the world stays
    assert np.abs(rest[:16]).max() < 0.05
    aff = camera.fit_motion(flow, model="affine")
    assert camera.corner_shift(np.linalg.inv(aff) @ hom, 64, 64) < 0.05
    assert np.array_equal(camera.fit_motion(flow, keep=np.zeros((64, 64), bool)), np.eye(3))  # nothing to fit on
    line = np.zeros((64, 64), bool)
    line[30] = True  # the background seen along one row only: no homography, yet an invertible motion
    # A similarity (a zoom and a shift) is pinned down by one row: the 4-parameter fit finds it.
    assert camera.corner_shift(np.linalg.inv(camera.fit_motion(flow, keep=line)) @ hom, 64, 64) < 0.1
    wild = np.full((64, 64, 2), 40.0, np.float32)  # no camera moves 40 px between two nearby frames
    assert np.array_equal(camera.fit_motion(wild), np.eye(3))


def test_an_image_and_its_boxes_move_together_and_an_integer_shift_is_exact():
    g = torch.Generator().manual_seed(0)
    image = torch.rand(1, 3, 32, 32, generator=g)
    hom = torch.tensor(_homography(3, -2, size=32), dtype=torch.float32)[None]
    moved = camera.warp_image(image, hom)
    # Pixel (x, y) of the first frame is at (x + 3, y - 2) in the moved one.
    assert torch.allclose(moved[..., :30, 3:], image[..., 2:, :29], atol=1e-5)
    assert torch.allclose(camera.warp_image(image, torch.eye(3)[None]), image, atol=1e-6)
    boxes = torch.tensor([[[0.5, 0.5, 0.25, 0.125]]])
    out = camera.warp_boxes(boxes, hom, 32)
    assert torch.allclose(out, torch.tensor([[[0.5 + 3 / 32, 0.5 - 2 / 32, 0.25, 0.125]]]), atol=1e-6)
    back = camera.warp_boxes(out, torch.linalg.inv(hom), 32)
    assert torch.allclose(back, boxes, atol=1e-6)
    two = camera.extrapolate(hom, 2)
    assert torch.allclose(two[1][0, :2, 2], torch.tensor([6.0, -4.0]))


def test_a_zoom_moves_a_drawn_square_and_its_box_alike():
    size = 64
    image = torch.zeros(1, 1, size, size)
    image[..., 20:32, 24:40] = 1.0  # pixels 24..39 x 20..31: the box [24, 20, 40, 32) in continuous coordinates
    box = torch.tensor([[[32 / size, 26 / size, 16 / size, 12 / size]]])
    zoom = torch.tensor(_homography(0.0, 0.0, zoom=1.5, size=size), dtype=torch.float32)[None]
    moved = camera.warp_image(image, zoom)[0, 0] > 0.5
    ys, xs = torch.nonzero(moved, as_tuple=True)
    drawn = torch.tensor([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], dtype=torch.float32)
    cx, cy, w, h = (camera.warp_boxes(box, zoom, size)[0, 0] * size).tolist()
    assert torch.allclose(torch.tensor([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]), drawn, atol=1.0)
    centred = torch.tensor([[[0.5, 0.5, 0.25, 0.25]]])  # a box about the image centre stays centred
    assert torch.allclose(camera.warp_boxes(centred, zoom, size)[0, 0, :2], torch.tensor([0.5, 0.5]), atol=1e-6)


def _textured(size: int = 64, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (size // 4, size // 4, 3)).astype(np.uint8)
    return np.kron(small, np.ones((4, 4, 1), np.uint8))


def test_pseudo_labels_find_the_moving_object_and_not_the_panning_background():
    from opa.motion.flow import dis_flow
    size = 64
    world = _textured(size + 16)
    a = world[8:8 + size, 8:8 + size].copy()
    b = world[8:8 + size, 11:11 + size].copy()  # the camera panned: the background slides 3 px left
    block = _textured(16, seed=5)  # a textured block: flow has something to follow inside it
    a[20:36, 30:46] = block
    b[28:44, 27:43] = block  # the block fell 8 px (and slid with the view)
    flow = dis_flow("fine")(a, b)
    auto = PseudoLabelConfig(size=size, camera="auto", split="none")
    still = PseudoLabelConfig(size=size, camera="still", split="none")
    rest, took = object_flow(flow, auto)
    assert took
    hulls = frame_hulls(rest, a, auto)
    assert len(hulls) == 1
    x0, y0 = hulls[0].min(0)
    x1, y1 = hulls[0].max(0)
    assert 26 <= x0 and x1 <= 50 and 16 <= y0 and y1 <= 46  # the block, not the frame
    whole = frame_hulls(object_flow(flow, still)[0], a, still)
    assert max(float(np.ptp(h[:, 0])) for h in whole) > 50  # without it, the whole background "moves"
    calm, took = object_flow(camera.motion_field(np.eye(3), size, size), auto)
    assert not took  # a still camera's flow is left as it was


def _opa(**kw) -> OPA:
    torch.manual_seed(0)
    cfg = ModelConfig(segmenter=SegmenterConfig(backbone="resnet18", init="none", image_size=64),
                      dynamics=DynamicsConfig(feature_channels=256, velocity=True), entities=2, copy_from="input",
                      generator=GeneratorConfig(appearance="warp", mask_edges="guided", fill="inpaint",
                                                refine_background=False), **kw)
    return OPA(cfg, load_init=False).eval()


def test_with_the_camera_modelled_a_pan_is_predicted_where_still_copies_the_frame():
    world = torch.tensor(_textured(96, seed=1)).permute(2, 0, 1).float()[None] / 255
    view = [world[..., 16:80, 16 + 2 * t:80 + 2 * t] for t in range(3)]  # 2 px a frame to the left
    history, image, truth = view[0][:, None], view[1], view[2]
    with torch.no_grad():
        still = _opa(min_score=1.01).rollout(image, 1, history=history)[0]["I_hat"]
        moving = _opa(min_score=1.01, camera="homography").rollout(image, 1, history=history)[0]["I_hat"]
    assert torch.equal(still, image)  # nothing found, no camera: the input frame
    inner = (..., slice(8, 56), slice(8, 56))
    err_moving = ((moving - truth)[inner] ** 2).mean()
    err_copy = ((image - truth)[inner] ** 2).mean()
    assert err_moving < 0.05 * err_copy


def test_the_camera_needs_the_input_frame_to_copy_from():
    with pytest.raises(ValueError, match="copy_from"):
        ModelConfig(camera="affine")


def test_predict_reads_the_context_frames_before_the_input_of_a_video(tmp_path):
    from opa.io import write_image
    from opa.predict import Predictor, read_history

    world = _textured(96, seed=1)
    views = [world[16:80, 16 + 2 * t:80 + 2 * t] for t in range(4)]
    for t, v in enumerate(views):
        write_image(tmp_path / f"{t:05d}.png", np.ascontiguousarray(v))
    history = read_history(tmp_path, 2, 1)
    assert len(history) == 1 and np.array_equal(history[0], views[1])
    with pytest.raises(ValueError, match="before --frame 0"):
        read_history(tmp_path, 0, 1)
    predictor = Predictor(_opa(min_score=1.01, camera="homography"), 64, context=2)
    said: list[str] = []
    pred = predictor.predict(views[2], 1, log=said.append, history=history)
    copied = predictor.predict(views[2], 1, log=said.append)
    assert np.array_equal(copied.frames[0], views[2]) and "2 context frames" in said[-1]
    inner = (slice(8, 56), slice(8, 56))
    err = ((pred.frames[0].astype(float) - views[3])[inner] ** 2).mean()
    assert err < 0.05 * ((views[2].astype(float) - views[3])[inner] ** 2).mean()


def test_a_run_with_the_camera_modelled_needs_two_context_frames_and_no_dynamics_stage():
    from opa import config as config_lib
    from opa.training.config import TrainConfig

    base = ["model.camera=homography", "model.copy_from=input", "model.dynamics.velocity=true"]
    with pytest.raises(ValueError, match="val_clips.context"):
        config_lib.load(TrainConfig, None, base)
    two = base + ["clips.context=2", "val_clips.context=2"]
    with pytest.raises(ValueError, match="dynamics_share"):
        config_lib.load(TrainConfig, None, two + ["staged.dynamics_share=0.3"])
    assert config_lib.load(TrainConfig, None, two).model.camera == "homography"


def test_for_the_oracle_a_block_at_rest_under_a_panning_camera_is_at_rest_for_d():
    """Static objects filmed by a panning camera: with model.camera, D holding its boxes is exactly right
    (its targets have the camera's motion taken out, and its observed velocity is nil); without, the same
    held boxes are scored against objects that slide across the image."""
    size, pan = 64, 3
    world = torch.tensor(_textured(112, seed=2)).permute(2, 0, 1).float() / 255
    world[:, 40:56, 44:60] = torch.tensor([1.0, 0.0, 0.0])[:, None, None]  # a red block on the background
    world[:, 60:72, 70:80] = torch.tensor([0.0, 0.0, 1.0])[:, None, None]
    frames = torch.stack([world[:, 16:16 + size, 16 + pan * t:16 + pan * t + size] for t in range(5)])[None]
    boxes = torch.tensor([[44.0, 40.0, 60.0, 56.0], [70.0, 60.0, 80.0, 72.0]])
    shifted = torch.stack([boxes - torch.tensor([16.0 + pan * t, 16.0, 16.0 + pan * t, 16.0]) for t in range(5)])
    masks = torch.zeros(1, 5, 2, size, size)
    for t in range(5):
        for o in range(2):
            x0, y0, x1, y1 = shifted[t, o].int().tolist()
            masks[0, t, o, y0:y1, x0:x1] = 1.0
    gt = {"boxes": shifted[None], "masks": masks, "visible": torch.ones(1, 5, 2, dtype=torch.bool),
          "valid": torch.ones(1, 2, dtype=torch.bool)}

    def held_box_error(cam: str) -> tuple[float, torch.Tensor]:
        torch.manual_seed(0)
        cfg = ModelConfig(segmenter=SegmenterConfig(backbone="resnet18", init="none", image_size=size),
                          dynamics=DynamicsConfig(feature_channels=256, velocity=True), entities=2,
                          copy_from="input", camera=cam,
                          generator=GeneratorConfig(appearance="warp", fill="inpaint", refine_background=False))
        model = OPA(cfg, oracle=True, load_init=False).eval()
        model.dynamics.hold_boxes = True
        with torch.no_grad():
            terms, outs = model.losses(frames, gt=gt, context=2)
        return float(terms["L_con_box"]), outs[0]["boxes"]
    moving, boxes_moving = held_box_error("homography")
    still, _ = held_box_error("still")
    assert moving < 1e-5 < 1e-3 < still
    # What G draws and the model reports is in the image: the held block moved with the camera.
    true = gt["boxes"][0, 2]
    centre = (true[:, :2] + true[:, 2:]) / 2 / size
    assert torch.allclose(boxes_moving[0, :, :2], centre, atol=0.5 / size)


def test_where_the_pseudo_labels_saw_the_camera_move_training_models_it_by_itself():
    from dataclasses import replace

    from opa import config as config_lib
    from opa.motion.pseudo_labels import camera_moved_share
    from opa.training.config import TrainConfig, resolve_camera

    cpu = config_lib.load(TrainConfig, config_lib.PRESETS / "cpu.yaml")
    share = camera_moved_share({"info": {"camera_moved": {"pairs": 9, "of": 12}}})
    assert share == 0.75 and camera_moved_share({"info": {}}) is None  # labels from before it was recorded
    cfg, said = resolve_camera(cpu, share)
    assert cfg.model.camera == "homography" and cfg.model.dynamics.velocity
    assert cfg.clips.context == cfg.val_clips.context == 2
    # Validation predicts the same frames as before: one frame more before the input, the start moved back.
    assert cfg.val_clips.start == cpu.val_clips.start - cpu.val_clips.stride
    assert "75%" in said and "model.camera=homography" in said
    # A camera seldom moving, the option off, or another method: as configured, nothing said.
    for args in ((cpu, 0.2), (replace(cpu, camera_auto=None), 0.75), (replace(cpu, method="simvp"), 0.75)):
        assert resolve_camera(*args) == (args[0], None)
    # Where the camera model cannot be used, one line says why and the config is kept.
    movers = config_lib.load(TrainConfig, config_lib.PRESETS / "cpu-context2.yaml")
    kept, why = resolve_camera(movers, 0.75)
    assert kept == movers and "not used" in why and "model.movers" in why
