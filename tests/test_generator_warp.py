"""G drawing objects by one warp from the input frame, the fills of what they uncover, sharpness."""
from __future__ import annotations

import pytest
import torch

from opa.model.boxes import warp
from opa.model.generator import Generator, GeneratorConfig, guided_filter


def _square_scene(size: int = 32):
    """A red 8 px square on a smooth two-tone background, its box and a full mask."""
    image = torch.zeros(1, 3, size, size)
    image[:, 2] = torch.linspace(0.2, 0.6, size)[None, :]  # a blue ramp left to right
    image[:, 0, 8:16, 8:16] = 0.9
    image[:, 1:, 8:16, 8:16] = 0.0
    box = torch.tensor([[[12 / size, 12 / size, 8 / size, 8 / size]]])
    return image, box, torch.ones(1, 1, 14, 14)


def test_warp_gives_equal_boxes_their_pixels_back_and_shifts_whole_pixels_exactly():
    image = torch.rand(2, 3, 64, 64)
    boxes = torch.tensor([[[0.5, 0.5, 0.25, 0.25], [0.3, 0.6, 0.125, 0.2]]]).repeat(2, 1, 1)
    held = warp(image, boxes, boxes)
    assert torch.equal(held[:, 0], image) and torch.equal(held[:, 1], image)
    moved = boxes.clone()
    moved[..., 0] += 4 / 64  # 4 px right and 3 px up
    moved[..., 1] -= 3 / 64
    out = warp(image, boxes, moved)
    assert torch.equal(out[:, 0, :, :-3, 4:], image[:, :, 3:, :-4])


def test_warp_scales_about_the_box_and_has_box_gradient():
    image = torch.zeros(1, 3, 32, 32)
    image[:, :, 12:20, 12:20] = 1.0  # an 8 px square centred at 16
    src = torch.tensor([[[0.5, 0.5, 0.25, 0.25]]])
    dst = torch.tensor([[[0.5, 0.5, 0.5, 0.5]]], requires_grad=True)  # twice the size, same centre
    out = warp(image, src, dst)
    assert torch.allclose(out[0, 0, 0, 10:22, 10:22], torch.ones(12, 12))
    assert out[0, 0, 0, :6].abs().sum() == 0 and out[0, 0, 0, 26:].abs().sum() == 0
    out[..., :16].sum().backward()
    assert dst.grad.abs().sum() > 0


@pytest.mark.parametrize("fill", ["psi", "inpaint"])
@pytest.mark.parametrize("edges", ["none", "guided"])
def test_an_untrained_warping_g_with_the_boxes_held_returns_the_input_frame_exactly(fill, edges):
    g = Generator(GeneratorConfig(feature_channels=8, appearance="warp", fill=fill, mask_edges=edges))
    torch.manual_seed(0)
    image = torch.rand(2, 3, 32, 32)
    boxes = 0.3 + 0.4 * torch.rand(2, 3, 4)
    masks = torch.rand(2, 3, 14, 14)
    valid = torch.tensor([[True, True, False], [True, False, False]])
    # D changed the patch (features and mask): G still draws the object from the frame.
    out = g(image, boxes, masks, boxes, torch.randn(2, 3, 8, 14, 14), torch.rand(2, 3, 14, 14), valid)
    assert torch.equal(out["I_hat"], image)
    assert out["M_synth"].abs().sum() == 0


def test_without_f_s_correction_a_trained_g_still_returns_held_objects_exactly():
    # generator.correct=false, refine=false: nothing G learns can blur an object that stays (docs/results.md:
    # on the quickstart's oracle it scored worse than the default, which learns to hedge).
    g = Generator(GeneratorConfig(feature_channels=8, appearance="warp", fill="inpaint", correct=False, refine=False))
    for p in g.parameters():  # as after training: any weights
        torch.nn.init.normal_(p)
    image, box, mask = _square_scene()
    feats = torch.randn(1, 1, 8, 14, 14)
    valid = torch.ones(1, 1, dtype=torch.bool)
    assert torch.equal(g(image, box, mask, box, feats, mask, valid)["I_hat"], image)
    moved = box.clone()
    moved[..., 0] += 4 / 32
    out = g(image, box, mask, moved, feats, mask, valid)["I_hat"]
    assert torch.equal(out[..., 8:16, 12:20], image[..., 8:16, 8:16])  # the square, 4 px right, intact


def test_an_object_moved_by_whole_pixels_arrives_intact_and_inpainting_fills_where_it_was():
    image, box, mask = _square_scene()
    g = Generator(GeneratorConfig(feature_channels=8, appearance="warp", fill="inpaint", refine=False))
    moved = box.clone()
    moved[..., 1] += 8 / 32  # 8 px down: the square leaves rows 8-16 entirely
    out = g(image, box, mask, moved, torch.randn(1, 1, 8, 14, 14), mask, torch.tensor([[True]]))
    pred = out["I_hat"][0]
    # Inside its new place (away from the mask's soft edge) the square's pixels are the input's, bit for bit.
    assert torch.equal(pred[:, 18:22, 10:14], image[0, :, 10:14, 10:14])
    # Where it was, the background ramp comes back, not red.
    hole = pred[:, 9:15, 9:15]
    ramp = torch.linspace(0.2, 0.6, 32)[9:15]
    assert hole[0].max() < 0.15 and (hole[2] - ramp).abs().max() < 0.1
    # Pixels far from the square are the input's own.
    assert torch.equal(pred[:, :, 26:], image[0, :, :, 26:])


def test_psi_fill_against_inpainting_on_the_same_hole():
    image, box, mask = _square_scene()
    moved = box.clone()
    moved[..., 1] += 8 / 32
    feats = torch.randn(1, 1, 8, 14, 14)
    outs = {}
    for fill in ("psi", "inpaint"):
        torch.manual_seed(0)
        g = Generator(GeneratorConfig(feature_channels=8, appearance="warp", fill=fill, refine=False))
        outs[fill] = g(image, box, mask, moved, feats, mask, torch.tensor([[True]]))["I_hat"]
    # An untrained Psi paints its own guess.
    assert not torch.allclose(outs["psi"], outs["inpaint"], atol=0.05)


def test_guided_masks_follow_the_object_edge():
    image, _, _ = _square_scene()
    gray = image.mean(1, keepdim=True)
    soft = torch.zeros(1, 1, 32, 32)
    soft[..., 6:18, 6:18] = 0.5  # a mask too large and unsure, as a 14 px patch pasted into a box is
    soft[..., 8:16, 8:16] = 0.9
    sharp = guided_filter(gray, soft, radius=2, eps=1e-3)
    inside, ring = sharp[0, 0, 10:14, 10:14], sharp[0, 0, 6, 6:18]
    assert inside.min() > 0.75 and ring.max() < soft[0, 0, 6, 6:18].max()


def test_an_untrained_warping_oracle_with_d_s_boxes_held_predicts_copy_last():
    from opa.model.dynamics import DynamicsConfig
    from opa.model.opa import OPA, ModelConfig
    from opa.segmenter.model import SegmenterConfig

    cfg = ModelConfig(segmenter=SegmenterConfig(backbone="resnet18", init="none", image_size=32),
                      dynamics=DynamicsConfig(feature_channels=256), entities=2, copy_from="input",
                      generator=GeneratorConfig(appearance="warp", fill="inpaint"))
    model = OPA(cfg, oracle=True, load_init=False).eval()
    model.dynamics.hold_boxes = True
    image, _, _ = _square_scene()
    m = torch.zeros(1, 1, 1, 32, 32)
    m[..., 8:16, 8:16] = 1
    gt = {"boxes": torch.tensor([[[[8.0, 8.0, 16.0, 16.0]]]]), "masks": m,
          "visible": torch.ones(1, 1, 1, dtype=torch.bool), "valid": torch.ones(1, 1, dtype=torch.bool)}
    with torch.no_grad():
        outs = model.rollout(image, 3, gt)
    for out in outs:
        assert torch.equal(out["I_hat"], image)


def test_masks_at_28_px_follow_an_outline_that_14_px_blur():
    """generator.mask_size 28: the segmenter's own masks pasted into a 56 px box keep a 2 px notch that
    the 14 px patch mask smears."""
    from opa.model.entities import select_entities
    from opa.segmenter.model import Detections

    fine = torch.ones(1, 28, 28)
    fine[:, :, 12:14] = 0.0  # a notch 2 mask pixels wide: 4 px in a 56 px box
    truth = torch.nn.functional.interpolate(fine[None], size=(56, 56), mode="nearest")[0, 0]
    det = Detections(boxes=torch.tensor([[4.0, 4.0, 60.0, 60.0]]), scores=torch.ones(1), masks=fine,
                     features=torch.zeros(1, 8, 14, 14))
    errors = {}
    for size in (14, 28):
        g = Generator(GeneratorConfig(feature_channels=8, appearance="warp", mask_size=size))
        ent = select_entities([det], 1, 64, 14, shape=size)
        assert ent.drawn.shape[-1] == size and ent.masks.shape[-1] == 14  # D reads 14 px either way
        out = g(torch.rand(1, 3, 64, 64), ent.boxes, ent.drawn, ent.boxes, ent.feats, ent.masks, ent.valid)
        errors[size] = (out["M_seg"][0, 0, 0, 4:60, 4:60] - truth).abs().mean().item()
    assert errors[28] < 0.6 * errors[14]
