"""Dynamics D and generator G on hand-made inputs with known answers."""
from __future__ import annotations

import pytest
import torch

from opa.model.dynamics import Dynamics, DynamicsConfig, cxcywh_to_xyxy, xyxy_to_cxcywh
from opa.model.generator import Generator, GeneratorConfig, paste

torch.manual_seed(0)


def test_box_conversions_round_trip():
    xyxy = torch.tensor([[10.0, 20.0, 30.0, 60.0]])
    c = xyxy_to_cxcywh(xyxy, 100)
    assert torch.allclose(c, torch.tensor([[0.2, 0.4, 0.2, 0.4]]))
    assert torch.allclose(cxcywh_to_xyxy(c, 100), xyxy)


def test_paste_puts_patch_where_the_box_says_and_has_box_gradient():
    patch = torch.ones(1, 1, 14, 14)
    box = torch.tensor([[0.25, 0.5, 0.25, 0.5]], requires_grad=True)  # x 8..24, y 16..48 at 64 px
    out = paste(patch, box, (64, 64))[0, 0]
    assert out[20:44, 10:22].min() > 0.99  # inside
    assert out[:, 30:].max() == 0 and out[:10].max() == 0 and out[54:].max() == 0  # outside
    assert abs(out.sum().item() - 16 * 32) < 20  # area of the box in pixels
    # The pasted mass's centre follows the box centre: moving the box right moves it.
    weight = torch.arange(64.0)[None, :]
    (out * weight).sum().backward()
    assert box.grad[0, 0] > 0 and box.grad.abs().sum() > 0


def _state(b=2, n=3, c=8, p=14):
    boxes = torch.tensor([[0.3, 0.4, 0.2, 0.2], [0.6, 0.5, 0.3, 0.2], [0.5, 0.8, 0.1, 0.1]]).expand(b, n, 4).clone()
    return boxes, torch.randn(b, n, c, p, p), torch.rand(b, n, p, p) * 0.9 + 0.05


def test_dynamics_with_zero_update_returns_input_state():
    cfg = DynamicsConfig(feature_channels=8)
    dyn = Dynamics(cfg)
    boxes, feats, masks = _state()
    nb, nf, nm = dyn(boxes, feats, masks)  # final layers start at zero
    assert torch.allclose(nb, boxes) and torch.allclose(nf, feats) and torch.allclose(nm, masks, atol=1e-5)


def test_dynamics_moves_only_centres_unless_resize_and_keeps_padding():
    boxes, feats, masks = _state()
    for resize in (False, True):
        dyn = Dynamics(DynamicsConfig(feature_channels=8, resize=resize, interaction="attention"))
        for p in dyn.parameters():
            torch.nn.init.normal_(p, std=0.05)
        valid = torch.tensor([[True, True, False], [True, False, False]])
        nb, nf, nm = dyn(boxes, feats, masks, valid)
        assert not torch.allclose(nb[valid][:, :2], boxes[valid][:, :2])
        assert torch.allclose(nb[valid][:, 2:], boxes[valid][:, 2:]) != resize
        assert torch.equal(nb[~valid], boxes[~valid]) and torch.equal(nf[~valid], feats[~valid])
        assert nm.min() >= 0 and nm.max() <= 1


def test_held_boxes_stay_put_while_the_patch_still_changes():
    # `opa evaluate --baselines static`: the same D with its motion switched off.
    boxes, feats, masks = _state()
    dyn = Dynamics(DynamicsConfig(feature_channels=8))
    for p in dyn.parameters():
        torch.nn.init.normal_(p, std=0.05)
    moving = dyn(boxes, feats, masks)
    dyn.hold_boxes = True
    held = dyn(boxes, feats, masks)
    assert not torch.allclose(moving[0], boxes) and torch.equal(held[0], boxes)
    assert torch.equal(held[1], moving[1]) and torch.equal(held[2], moving[2])


def test_a_second_order_d_moves_by_what_it_last_moved_and_a_first_order_one_ignores_it():
    boxes, feats, masks = _state()
    still = torch.zeros(2, 3, 2)
    falling = torch.tensor([0.0, 0.03]).expand(2, 3, 2)
    for velocity in (True, False):
        torch.manual_seed(1)
        dyn = Dynamics(DynamicsConfig(feature_channels=8, velocity=velocity))
        for p in dyn.parameters():
            torch.nn.init.normal_(p, std=0.1)
        at_rest = dyn(boxes, feats, masks, velocity=still)[0]
        assert torch.equal(dyn(boxes, feats, masks)[0], at_rest)  # no velocity given: at rest
        moving = dyn(boxes, feats, masks, velocity=falling)[0]
        assert torch.allclose(moving, at_rest) != velocity


def test_an_untrained_d_with_inertia_carries_the_observed_motion_on_and_holds_still_when_held():
    # dynamics.inertia: a block seen falling keeps falling until D learns otherwise; static still holds it.
    boxes, feats, masks = _state()
    falling = torch.tensor([0.0, 0.03]).expand(2, 3, 2)
    for inertia in (True, False):
        dyn = Dynamics(DynamicsConfig(feature_channels=8, velocity=True, inertia=inertia))  # to_box starts at zero
        moved = dyn(boxes, feats, masks, velocity=falling)[0]
        assert torch.allclose(moved[..., :2], boxes[..., :2] + (falling if inertia else 0))
        assert torch.equal(moved[..., 2:], boxes[..., 2:])
        assert torch.equal(dyn(boxes, feats, masks)[0], boxes)  # at rest: nothing to carry on
        dyn.hold_boxes = True
        assert torch.equal(dyn(boxes, feats, masks, velocity=falling)[0], boxes)
    with pytest.raises(ValueError, match="inertia needs dynamics.velocity"):
        Dynamics(DynamicsConfig(feature_channels=8, inertia=True))


def test_a_mask_only_d_moves_boxes_the_same_whatever_the_features_look_like():
    # dynamics.inputs=mask: a new texture or light changes the RoIAlign features, never where D sends a block.
    boxes, feats, masks = _state()
    for inputs in ("mask", "features+mask"):
        torch.manual_seed(2)
        dyn = Dynamics(DynamicsConfig(feature_channels=8, inputs=inputs, interaction="attention", hidden=16, heads=4))
        for p in dyn.parameters():
            torch.nn.init.normal_(p, std=0.1)
        plain = dyn(boxes, feats, masks)[0]
        relit = dyn(boxes, 3 * feats + 1, masks)[0]
        assert torch.equal(plain, relit) == (inputs == "mask")
        assert not torch.allclose(dyn(boxes, feats, masks.flip(-1))[0], plain)  # the shape still counts


def test_the_rollout_hands_d_each_step_s_motion():
    from opa.model.entities import Entities
    from opa.model.opa import OPA, ModelConfig
    from opa.segmenter.model import SegmenterConfig

    cfg = ModelConfig(segmenter=SegmenterConfig(backbone="resnet18", init="none", image_size=32),
                      dynamics=DynamicsConfig(feature_channels=256, velocity=True), entities=3)
    model = OPA(cfg).eval()
    for p in model.dynamics.to_box.parameters():
        torch.nn.init.normal_(p, std=0.05)
    boxes, feats, masks = _state(b=1, c=256)
    state = Entities(boxes, feats, masks, torch.ones(1, 3, dtype=torch.bool), torch.ones(1, 3))
    seen = []
    real_forward = model.dynamics.forward

    def spy(b, f, m, valid=None, velocity=None):
        seen.append(velocity)
        return real_forward(b, f, m, valid, velocity)

    model.dynamics.forward = spy
    with torch.no_grad():
        outs = model.unroll(torch.rand(1, 3, 32, 32), state, 3)
    assert seen[0] is None
    for k in (1, 2):
        assert torch.allclose(seen[k], outs[k - 1]["boxes"][..., :2] - outs[k - 1]["boxes_in"][..., :2])
    assert seen[1].abs().sum() > 0


def _randomised(module):
    torch.manual_seed(3)
    for p in module.parameters():
        torch.nn.init.normal_(p, std=0.05)
    return module


@pytest.mark.parametrize("interaction", ["none", "attention"])
def test_an_empty_slot_changes_nothing_d_predicts_or_learns(interaction):
    # D's convolutions see the valid slots only: whatever an empty slot holds (NaN features and mask here)
    # the valid entities' next state and D's gradients are those of the same entities with no slot beside them.
    dyn = _randomised(Dynamics(DynamicsConfig(feature_channels=8, interaction=interaction)))
    boxes, feats, masks = _state(b=1)
    junk_feats, junk_masks = feats.clone(), masks.clone()
    junk_feats[0, 1], junk_masks[0, 1] = float("nan"), float("nan")
    runs = []
    for args in ((boxes, junk_feats, junk_masks, torch.tensor([[True, False, True]])),
                 (boxes[:, [0, 2]], feats[:, [0, 2]], masks[:, [0, 2]], torch.ones(1, 2, dtype=torch.bool))):
        dyn.zero_grad()
        nb, nf, nm = dyn(*args)
        keep = [0, 2] if nb.shape[1] == 3 else [0, 1]
        (nb[:, keep].sum() + nf[:, keep].sum() + nm[:, keep].sum()).backward()
        runs.append(((nb[:, keep], nf[:, keep], nm[:, keep]), [p.grad.clone() for p in dyn.parameters()]))
    (with_empty, grads_empty), (alone, grads_alone) = runs
    for a, b in zip(with_empty, alone):
        assert torch.allclose(a, b, atol=1e-6)
    assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(grads_empty, grads_alone))
    assert any(g.abs().sum() > 0 for g in grads_empty)


def test_an_empty_slot_changes_nothing_a_warping_g_draws():
    # G warps, corrects and pastes the valid slots only; an empty one, whatever it holds, draws nothing.
    g = _randomised(Generator(GeneratorConfig(feature_channels=8, appearance="warp", fill="inpaint",
                                              mask_edges="guided", refine_background=False)))
    boxes, feats, masks = _state(b=1, c=8)
    image = torch.rand(1, 3, 32, 32)
    moved = boxes.clone()
    moved[..., 0] += 0.07
    junk = torch.rand(1, 3, 4) * 0.5 + 0.25
    both = g(image, torch.cat([boxes[:, :1], junk[:, 1:2], boxes[:, 2:]], 1), masks,
             torch.cat([moved[:, :1], junk[:, 1:2], moved[:, 2:]], 1), feats * 3, masks,
             torch.tensor([[True, False, True]]))
    alone = g(image, boxes[:, [0, 2]], masks[:, [0, 2]], moved[:, [0, 2]], feats[:, [0, 2]] * 3, masks[:, [0, 2]],
              torch.ones(1, 2, dtype=torch.bool))
    assert not torch.allclose(alone["I_hat"], image, atol=1e-3)
    assert torch.allclose(both["I_hat"], alone["I_hat"], atol=1e-5)
    assert both["M_dyn"][:, 1].abs().sum() == 0
    none = g(image, boxes, masks, moved, feats * 3, masks, torch.zeros(1, 3, dtype=torch.bool))
    assert torch.equal(none["I_hat"], image)


def _generate(n_valid=2, refine=True):
    g = Generator(GeneratorConfig(feature_channels=8, refine=refine))
    boxes, feats, masks = _state(b=1, c=8)
    valid = torch.tensor([[True] * n_valid + [False] * (3 - n_valid)])
    image = torch.rand(1, 3, 32, 32)
    moved = boxes.clone()
    moved[..., 0] += 0.1
    return g, g(image, boxes, torch.ones_like(masks), moved, feats, torch.ones_like(masks), valid), image


def test_masks_partition_the_image():
    _, out, _ = _generate()
    total = out["M_back"] + out["M_synth"] + out["M_dyn_weighted"].sum(1)
    assert torch.allclose(total, torch.ones_like(total), atol=1e-5)
    assert out["M_back"].min() >= 0 and out["M_synth"].min() >= 0
    # Background is copied where no object was or will be, and only there.
    far = out["M_seg"].sum(1) + out["M_dyn"].sum(1) == 0
    assert torch.allclose(out["M_back"][far], torch.ones_like(out["M_back"][far]))


def test_background_pixels_come_from_the_input_frame_and_parts_sum():
    g, out, image = _generate(refine=False)
    assert torch.allclose(out["I_un"], out["I_back"] + out["I_obj"] + out["I_synth"])
    assert torch.equal(out["I_hat"], out["I_un"])  # no refiner
    far = (out["M_back"] == 1).expand_as(image)
    assert torch.allclose(out["I_hat"][far], image[far])


def test_refiner_starts_as_identity_and_invalid_entities_draw_nothing():
    _, out, _ = _generate(n_valid=0)
    assert torch.allclose(out["I_hat"], out["I_un"].clamp(0, 1))
    assert out["M_dyn"].abs().sum() == 0 and out["I_obj"].abs().sum() == 0


def test_refinement_can_be_kept_off_the_copied_background():
    torch.manual_seed(0)
    g = Generator(GeneratorConfig(feature_channels=8, refine_background=False))
    torch.nn.init.normal_(g.refiner.out.weight, std=0.5)  # a refiner that has learnt to change things
    image = torch.rand(1, 3, 32, 32)
    box = torch.tensor([[[0.3, 0.3, 0.2, 0.2]]])
    ones = torch.ones(1, 1, 14, 14)
    out = g(image, box, ones, box, torch.randn(1, 1, 8, 14, 14), ones, torch.tensor([[True]]))
    far = (out["M_back"] == 1).expand_as(image)
    assert torch.equal(out["I_hat"][far], image[far])  # the background is an exact copy
    assert not torch.allclose(out["I_hat"][~far], out["I_un"][~far])  # the refiner still works on the objects


def test_unsure_detections_are_no_entities_and_then_the_frame_is_copied():
    from opa.model.entities import select_entities
    from opa.segmenter.model import Detections

    boxes = torch.tensor([[4.0, 4.0, 20.0, 20.0], [30.0, 30.0, 50.0, 50.0]])
    dets = [Detections(boxes, torch.tensor([0.95, 0.6]), torch.ones(2, 28, 28), torch.randn(2, 8, 14, 14)),
            Detections(boxes[:1], torch.tensor([0.5]), torch.ones(1, 28, 28), torch.randn(1, 8, 14, 14))]
    ent = select_entities(dets, 3, 64, 14, min_score=0.9)
    assert ent.valid.tolist() == [[True, False, False], [False, False, False]]
    assert select_entities(dets, 3, 64, 14).valid.tolist() == [[True, True, False], [True, False, False]]
    # No entity: G copies the frame as it is, when the refiner keeps off the background.
    g = Generator(GeneratorConfig(feature_channels=8, refine_background=False))
    image = torch.rand(2, 3, 64, 64)
    out = g(image, ent.boxes, ent.masks, ent.boxes, ent.feats, ent.masks, ent.valid)
    assert torch.equal(out["I_hat"][1], image[1])
