"""A moving camera: its motion fitted on the background alone, taken out of the pseudo labels' flow, rendered
by the simulator with ground truth, and carried into OPA's predicted frames."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from opa import camera
from opa.dynamics import DynamicsConfig
from opa.generator import GeneratorConfig
from opa.model import OPA, ModelConfig
from opa.pseudo_labels import PseudoLabelConfig, frame_hulls, object_flow
from opa.segmenter import SegmenterConfig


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
    assert abs(np.linalg.det(camera.fit_motion(flow, keep=line))) > 0.25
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


def _textured(size: int = 64, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (size // 4, size // 4, 3)).astype(np.uint8)
    return np.kron(small, np.ones((4, 4, 1), np.uint8))


def test_pseudo_labels_find_the_moving_object_and_not_the_panning_background():
    from opa.flow import dis_flow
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
    from opa.run_config import TrainConfig

    base = ["model.camera=homography", "model.copy_from=input", "model.dynamics.velocity=true"]
    with pytest.raises(ValueError, match="context"):
        config_lib.load(TrainConfig, None, base)
    two = base + ["clips.context=2", "val_clips.context=2"]
    with pytest.raises(ValueError, match="dynamics_share"):
        config_lib.load(TrainConfig, None, two + ["staged.dynamics_share=0.3"])
    assert config_lib.load(TrainConfig, None, two).model.camera == "homography"
