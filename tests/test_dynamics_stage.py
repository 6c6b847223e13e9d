"""The relational D (entities see each other) and the dynamics stage (D alone on the detection cache)."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from opa import config as config_lib
from opa.model.dynamics import Dynamics, DynamicsConfig
from opa.model.entities import FrameObjects, observe_velocity
from opa.model.opa import OPA
from opa.training.train import TrainConfig

TINY = Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"
QUIET = lambda m: None  # noqa: E731


def _cfg(*overrides: str) -> TrainConfig:
    return config_lib.load(TrainConfig, TINY, list(overrides))


def _entities(b: int = 2, n: int = 4, c: int = 8, p: int = 14):
    g = torch.Generator().manual_seed(0)
    boxes = torch.cat([0.2 + 0.6 * torch.rand(b, n, 2, generator=g), 0.1 + 0.1 * torch.rand(b, n, 2, generator=g)], -1)
    return boxes, torch.randn(b, n, c, p, p, generator=g), torch.rand(b, n, p, p, generator=g)


def _moving_d(interaction: str) -> Dynamics:
    torch.manual_seed(0)
    d = Dynamics(DynamicsConfig(feature_channels=8, patch_size=14, latent=16, hidden=16, layers=1, width=16,
                                interaction=interaction))
    torch.nn.init.normal_(d.to_box.weight, std=0.5)  # a trained D moves boxes; an untrained one holds them
    return d.eval()


def test_relational_d_moves_an_entity_by_where_the_others_are():
    boxes, feats, masks = _entities()
    valid = torch.tensor([[True, True, True, False], [True, True, False, False]])
    d = _moving_d("attention")
    with torch.no_grad():
        before = d(boxes, feats, masks, valid)[0]
        moved = boxes.clone()
        moved[:, 1, :2] += 0.1  # another valid entity moves
        after = d(moved, feats, masks, valid)[0]
        hidden = boxes.clone()
        hidden[:, 3, :2] += 0.1  # an invalid one: no one may see it
        unseen = d(hidden, feats, masks, valid)[0]
    assert (after[:, 0] - before[:, 0]).abs().max() > 1e-4
    assert torch.allclose(unseen[:, :3], before[:, :3], atol=1e-6)
    # An entity alone in its image gets no message: it moves as it would with the others masked out.
    alone = torch.tensor([[True, False, False, False]] * 2)
    with torch.no_grad():
        a = d(boxes, feats, masks, alone)[0][:, 0]
        far = boxes.clone()
        far[:, 1:, :2] = 0.9
        b = d(far, feats, masks, alone)[0][:, 0]
    assert torch.allclose(a, b, atol=1e-6) and torch.isfinite(a).all()


def test_the_papers_d_keeps_entities_independent():
    boxes, feats, masks = _entities()
    valid = torch.ones(2, 4, dtype=torch.bool)
    d = _moving_d("none")
    moved = boxes.clone()
    moved[:, 1, :2] += 0.1
    with torch.no_grad():
        assert torch.allclose(d(boxes, feats, masks, valid)[0][:, 0], d(moved, feats, masks, valid)[0][:, 0])


def test_slim_patch_path_keeps_the_authors_layout_by_default():
    # reduce 0 is the authors' conv stack: checkpoints written before the option load unchanged.
    d = Dynamics(DynamicsConfig())
    assert d.encoder.net[0].in_channels == 257 and d.encoder.net[0].out_channels == 128
    slim = Dynamics(DynamicsConfig(width=32, reduce=32))
    assert slim.encoder.net[0].kernel_size == (1, 1) and slim.decoder.net[-1].out_channels == 257
    n = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert n(slim) < n(d) / 5
    boxes, feats, masks = _entities(c=256, p=14)
    out = slim(boxes, feats, masks)  # an untrained D holds every box and patch
    assert torch.equal(out[0], boxes) and torch.allclose(out[1], feats)


def _falling_objects(b: int = 4, t: int = 4, d: int = 3, c: int = 256, p: int = 14, size: int = 64) -> FrameObjects:
    """Cached objects of clips whose every object falls 4 px a frame, features marking each object."""
    g = torch.Generator().manual_seed(1)
    x0 = 8 + 40 * torch.rand(b, 1, d, 1, generator=g)
    y0 = 4 + 20 * torch.rand(b, 1, d, 1, generator=g)
    y = y0 + 4.0 * torch.arange(t).view(1, t, 1, 1)
    boxes = torch.cat([x0.expand(b, t, d, 1), y, (x0 + 10).expand(b, t, d, 1), y + 10], -1)
    feats = torch.randn(b, 1, d, c, p, p, generator=g).expand(b, t, d, c, p, p).half()
    return FrameObjects(boxes=boxes, scores=torch.ones(b, t, d), masks=torch.ones(b, t, d, p, p) * 0.9,
                        feats=feats, count=torch.full((b, t), d))


def _dynamics_stage(model: OPA, steps: int = 150) -> dict[str, torch.Tensor]:
    """``steps`` dynamics-stage updates of D on falling objects; the last step's loss terms."""
    objects = _falling_objects(size=model.image_size)
    opt = torch.optim.Adam(model.dynamics.parameters(), lr=3e-3)
    for _ in range(steps):
        terms = model.dynamics_losses(objects)
        opt.zero_grad()
        terms["L"].backward()
        opt.step()
    return terms


def test_dynamics_stage_learns_motion_from_the_cache_alone():
    cfg = _cfg("model.dynamics.interaction=attention", "model.dynamics.reduce=32", "model.dynamics.width=32",
               "model.loss.con_box=100")
    torch.manual_seed(0)
    model = OPA(cfg.model, load_init=False)
    terms = _dynamics_stage(model)
    # G and the segmenter take no part: no frame is rendered.
    assert all(p.grad is None for p in [*model.generator.parameters(), *model.segmenter.parameters()])
    assert float(terms["L_con_box_static"]) > 0
    assert terms["L_con_box"].item() < 0.2 * terms["L_con_box_static"].item()


def test_dynamics_share_beyond_the_cached_share_is_refused():
    with pytest.raises(ValueError, match="dynamics_share"):
        _cfg("staged.share=0.3", "staged.dynamics_share=0.5")


def test_context_frames_start_each_entity_with_its_observed_motion():
    from opa.model.entities import Entities

    model = OPA(_cfg("model.velocity_gate=0.1").model, load_init=False)
    n = 3
    boxes = torch.tensor([[[0.3, 0.3, 0.1, 0.1], [0.6, 0.4, 0.1, 0.1], [0.5, 0.8, 0.1, 0.1]]])
    motion = torch.tensor([[[0.0, 0.05], [0.02, 0.0], [0.0, 0.3]]])  # the last too far to be the same object

    def ents(b: torch.Tensor) -> Entities:
        return Entities(b, torch.zeros(1, n, 4, 14, 14), torch.zeros(1, n, 14, 14), torch.ones(1, n, dtype=torch.bool),
                        torch.ones(1, n))

    earlier = boxes.clone()
    earlier[..., :2] -= motion
    # The segmenter's entities: associated by centroid in any order, gated.
    shuffled = ents(earlier[:, [2, 0, 1]])
    v = observe_velocity(ents(boxes), shuffled, model.cfg.velocity_gate).velocity
    assert torch.allclose(v[0, :2], motion[0, :2], atol=1e-6) and torch.equal(v[0, 2], torch.zeros(2))
    # The oracle's: the same object slot in both frames, whatever the distance.
    v = observe_velocity(ents(boxes), ents(earlier), model.cfg.velocity_gate, paired=True).velocity
    assert torch.allclose(v, motion, atol=1e-6)


def test_context_needs_a_d_that_reads_velocity():
    with pytest.raises(ValueError, match="dynamics.velocity"):
        _cfg("clips.context=2")


def test_future_detections_are_associated_with_the_predicted_entities():
    from opa.model.entities import Entities
    from opa.model.targets import associated
    from opa.segmenter.model import Detections

    model = OPA(_cfg("model.association=hungarian", "model.gate=0.1").model, load_init=False)
    s = model.image_size
    pred = Entities(torch.tensor([[[0.2, 0.2, 0.1, 0.1], [0.8, 0.8, 0.1, 0.1]]]), torch.zeros(1, 2, 256, 14, 14),
                    torch.zeros(1, 2, 14, 14), torch.ones(1, 2, dtype=torch.bool), torch.ones(1, 2))
    centres = torch.tensor([[0.22, 0.2], [0.78, 0.8]]) * s
    boxes = torch.cat([centres - 0.05 * s, centres + 0.05 * s], 1)
    dets = [Detections(boxes=boxes, scores=torch.tensor([0.95, 0.5]), masks=torch.ones(2, 28, 28),
                       features=torch.ones(2, 256, 14, 14))]
    tgt = associated(dets, pred, model.cfg)
    assert tgt["matched"][0].tolist() == [True, True]
    assert torch.allclose(tgt["boxes"][0, 0, :2], torch.tensor([0.22, 0.2]), atol=1e-5)


@pytest.mark.parametrize("targets", ["predicted", "tracked"])
def test_tracked_targets_follow_the_objects_whatever_d_predicts(targets, monkeypatch):
    """Two resting blocks side by side and a D that pushes every box onto its neighbour: associated with
    D's predicted boxes, the left block's target becomes the right block (its wrong motion rewarded);
    tracked, every target stays on its own block, so holding still is right and the push is all error."""
    model = OPA(_cfg(f"model.targets={targets}").model, load_init=False)
    s = model.image_size
    centres = torch.tensor([[0.3, 0.5], [0.5, 0.5]]) * s
    xyxy = torch.cat([centres - 0.05 * s, centres + 0.05 * s], 1)
    t = 3
    c = model.cfg.dynamics.feature_channels
    objects = FrameObjects(boxes=xyxy.expand(1, t, 2, 4).clone(), scores=torch.full((1, t, 2), 0.95),
                           masks=torch.ones(1, t, 2, 14, 14), feats=torch.zeros(1, t, 2, c, 14, 14),
                           count=torch.full((1, t), 2))
    real = model.dynamics.forward

    def pushed(boxes, feats, masks, valid, velocity=None):
        b, f, m = real(boxes, feats, masks, valid, velocity)
        return b + torch.tensor([0.2, 0.0, 0.0, 0.0]), f, m  # every box 0.2 of the image to the right

    monkeypatch.setattr(model.dynamics, "forward", pushed)
    with torch.no_grad():
        terms = model.dynamics_losses(objects)
    if targets == "tracked":
        assert float(terms["L_con_box_static"]) == pytest.approx(0.0, abs=1e-10)
        # Step 1 pushed 0.2, step 2 0.4 from where the blocks rest: (0.04 + 0.16) / 2.
        assert float(terms["L_con_box"]) == pytest.approx(0.1, abs=1e-5)
    else:
        assert float(terms["L_con_box_static"]) > 0  # holding still is scored against the wrong block
        assert float(terms["L_con_box"]) < 0.1


@pytest.mark.parametrize("targets", ["tracked", "extrapolated"])
def test_extrapolated_targets_keep_a_falling_block_that_passes_a_resting_one(targets):
    """A block falls 0.1 of the image a step past one at rest beside its path. By the third step the resting
    block is nearer to where the falling one was a step before than the falling one is: tracked, its target
    jumps to the resting block (teaching D that the fall stops there); extrapolated, it is looked for where it
    is heading and kept."""
    model = OPA(_cfg(f"model.targets={targets}").model, load_init=False)
    s = model.image_size
    falling = torch.tensor([[0.5, 0.2], [0.5, 0.3], [0.5, 0.4], [0.5, 0.5]])
    resting = torch.tensor([0.58, 0.45]).expand(4, 2)
    centres = torch.stack([falling, resting], 1) * s  # (T, 2 objects, 2)
    xyxy = torch.cat([centres - 0.04 * s, centres + 0.04 * s], -1)
    t = 4
    c = model.cfg.dynamics.feature_channels
    objects = FrameObjects(boxes=xyxy[None].clone(), scores=torch.tensor([0.95, 0.94]).expand(1, t, 2).clone(),
                           masks=torch.ones(1, t, 2, 14, 14), feats=torch.zeros(1, t, 2, c, 14, 14),
                           count=torch.full((1, t), 2))
    with torch.no_grad():
        _, outs = model.cached_losses(torch.zeros(1, t, 3, s, s), objects)
    e = int(torch.linalg.vector_norm(outs[0]["boxes_in"][0, :, :2].float() - falling[0], dim=-1).argmin())
    found = [out["target"]["boxes"][0, e, :2] for out in outs]
    assert torch.allclose(found[1], falling[2], atol=1e-4)  # both keep it while it is the nearer
    expected = falling[3] if targets == "extrapolated" else resting[0]
    assert torch.allclose(found[2], expected, atol=1e-4)


def test_an_l1_box_term_holds_a_block_that_falls_in_fewer_than_half_of_the_cases():
    from opa.model.entities import Entities
    from opa.model.losses import consistency

    # Three clips alike at the input frame: the block falls 0.09 in one of them, stays in two.
    start = torch.tensor([0.5, 0.4, 0.1, 0.1]).expand(3, 1, 4)
    fall = start.clone()
    fall[0, 0, 1] += 0.09
    tgt = {"boxes": fall, "matched": torch.ones(3, 1, dtype=torch.bool), "masks": torch.zeros(3, 1, 14, 14),
           "feats": torch.zeros(3, 1, 1, 14, 14)}

    def score(box_loss: str, dy: float) -> float:
        b = start.clone()
        b[..., 1] += dy
        ent = Entities(b, torch.zeros(3, 1, 1, 14, 14), torch.zeros(3, 1, 14, 14), torch.ones(3, 1, dtype=torch.bool),
                       torch.ones(3, 1))
        return float(consistency(ent, tgt, box_loss)[0])

    # The squared error's best single guess is the mean (0.03: a block part way down, in no clip's future);
    # the absolute error's is the median: a block that falls in fewer than half of the cases is held.
    assert score("l2", 0.03) < score("l2", 0.0) and score("l2", 0.03) < score("l2", 0.09)
    assert score("l1", 0.0) < score("l1", 0.03) < score("l1", 0.09)


def test_a_d_that_carries_the_features_still_learns_motion_and_keeps_each_entity_s_features():
    cfg = _cfg("model.dynamics.interaction=attention", "model.dynamics.inputs=mask", "model.dynamics.features=carry",
               "model.loss.con_box=100")
    torch.manual_seed(0)
    model = OPA(cfg.model, load_init=False)
    # The decoder gives the mask's change alone: one channel, whatever the features' width.
    assert model.dynamics.decoder.net[-1].out_channels == 1
    terms = _dynamics_stage(model)
    assert terms["L_con_box"].item() < 0.2 * terms["L_con_box_static"].item()
    # The patch term compares masks alone: the targets' features (each object's own) play no part.
    assert torch.isfinite(terms["L_con_patch"])
    boxes, feats, masks = _entities(c=model.cfg.dynamics.feature_channels)
    _, out_feats, out_masks = model.dynamics(boxes, feats, masks, torch.ones(2, 4, dtype=torch.bool))
    assert torch.equal(out_feats, feats) and not torch.equal(out_masks, masks)


def test_an_unknown_features_rule_is_refused():
    with pytest.raises(ValueError, match="features"):
        Dynamics(DynamicsConfig(features="guess"))
