"""Do no harm: where OPA finds nothing to move its frame is the input frame, and model.fallback copies the
input frame at the steps validation says the model loses, saying so."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from opa.model.dynamics import DynamicsConfig
from opa.model.generator import GeneratorConfig
from opa.model.opa import OPA, ModelConfig
from opa.segmenter.model import SegmenterConfig


def _model(**kw) -> OPA:
    torch.manual_seed(0)
    kw.setdefault("generator", GeneratorConfig(appearance="warp", mask_edges="guided", fill="inpaint"))
    cfg = ModelConfig(segmenter=SegmenterConfig(backbone="resnet18", init="none", image_size=32),
                      dynamics=DynamicsConfig(feature_channels=256), entities=2, copy_from="input", **kw)
    return OPA(cfg, load_init=False).eval()


def _image() -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    return torch.rand(2, 3, 32, 32, generator=g)


def test_with_no_entities_every_predicted_frame_is_the_input_bit_for_bit():
    model = _model(min_score=1.01)  # no detection scores above 1: no entities
    image = _image()
    with torch.no_grad():
        outs = model.rollout(image, 3)
    assert not outs[0]["valid"].any()
    for out in outs:
        assert torch.equal(out["I_hat"], image)


def test_the_default_model_and_every_training_preset_guard():
    from pathlib import Path

    from opa import config as config_lib
    from opa.quickstart import QuickstartConfig
    from opa.training.config import TrainConfig

    assert ModelConfig().fallback and _model().cfg.fallback
    presets = Path(__file__).resolve().parents[1] / "configs"
    for name in ("cpu.yaml", "paper.yaml", "tiny.yaml"):
        assert config_lib.load(TrainConfig, presets / name).model.fallback, name
    assert config_lib.load(QuickstartConfig, presets / "quickstart.yaml").train.model.fallback
    # A model whose checkpoint records no step (trained before the guard, or with it off) guards none.
    assert _model().fallback_steps() == []


def test_fallback_copies_the_input_where_validation_said_so_and_is_saved_with_the_model():
    model = _model(fallback=True)
    for p in model.generator.parameters():  # an untrained G may already give the input back: make it not
        torch.nn.init.normal_(p, std=0.2)
    image = _image()
    with torch.no_grad():
        own = model.rollout(image, 3)
    assert not torch.equal(own[1]["I_hat"], image)
    # Two validation clips: step 1 loses to copy-last on average, steps 2 and 3 win (step 3 on average only).
    clips = torch.tensor([[1.3, 0.8, 0.5], [1.1, 0.82, 1.2]])
    assert model.set_fallback(clips, torch.ones(2, 3)) == [1]
    # One clip is no evidence a win carries over: every step copies until more clips show the model helps.
    assert model.set_fallback(torch.tensor([[0.5, 0.5, 0.5]]), torch.ones(1, 3)) == [1, 2, 3]
    assert model.set_fallback(clips, torch.ones(2, 3)) == [1]
    with torch.no_grad():
        outs = model.rollout(image, 3)
        judged = model.rollout(image, 3, fallback=False)  # what validation scores
    assert torch.equal(outs[0]["I_hat"], image) and outs[0].get("fallback")
    assert torch.equal(outs[1]["I_hat"], own[1]["I_hat"]) and not outs[1].get("fallback")
    assert torch.equal(judged[0]["I_hat"], own[0]["I_hat"])

    again = _model(fallback=True)
    again.load_state_dict(model.state_dict())
    assert again.fallback_steps() == [1]
    old = {k: v for k, v in model.state_dict().items() if k != "copy_steps"}  # a checkpoint from before
    again.load_state_dict(old)
    assert again.fallback_steps() == []


def test_fallback_off_never_copies_whatever_validation_said():
    model = _model(fallback=False)
    model.set_fallback(torch.tensor([[2.0], [2.1]]), torch.ones(2, 1))
    assert model.fallback_steps() == []


def test_a_checkpoint_saved_with_motion_scales_still_loads():
    # Models once held per-step motion scales (a removed option) beside copy_steps: such checkpoints load.
    model = _model()
    state = {**model.state_dict(), "motion_scale": torch.full((64,), 0.5)}
    again = _model()
    again.load_state_dict(state)
    assert "motion_scale" not in again.state_dict()


def test_hold_below_draws_what_barely_moves_exactly_where_it_was_and_the_rest_where_d_says():
    # A trained G (any weights: F's correction and the refiner change what they touch) and a D that moves boxes.
    gen = GeneratorConfig(appearance="warp", mask_edges="guided", fill="inpaint", refine_background=False)
    free = _model(generator=gen)
    for p in list(free.dynamics.parameters()) + list(free.generator.parameters()):
        torch.nn.init.normal_(p, std=0.2)
    image = _image()
    with torch.no_grad():
        own = free.rollout(image, 2)
    start, valid = own[0]["boxes_in"], own[0]["valid"]
    assert valid.sum() >= 2 and not torch.equal(own[0]["I_hat"], image)
    shift = torch.linalg.vector_norm(own[0]["boxes"][..., :2] - start[..., :2], dim=-1) * 32
    moves = shift[valid].sort().values
    assert moves[0] < moves[-1]

    everything = _model(generator=gen, hold_below=float(moves[-1]) + 1.0)
    everything.load_state_dict(free.state_dict())
    with torch.no_grad():
        held = everything.rollout(image, 2)
    assert torch.equal(held[0]["I_hat"], image) and torch.equal(held[0]["boxes"], start)

    # Between the smallest and the largest move: the small movers stay put, the others go where D says.
    cut = float(moves[0] + moves[-1]) / 2
    some = _model(generator=gen, hold_below=cut)
    some.load_state_dict(free.state_dict())
    with torch.no_grad():
        part = some.rollout(image, 2)
    stay = valid & (shift < cut)
    assert stay.any() and (valid & ~stay).any()
    assert torch.equal(part[0]["held"], stay)
    assert torch.equal(part[0]["boxes"][stay], start[stay])
    assert torch.equal(part[0]["boxes"][valid & ~stay], own[0]["boxes"][valid & ~stay])
    assert torch.equal(part[1]["boxes_in"], own[1]["boxes_in"])  # D's own state is unchanged
    # At step k the threshold is k x hold_below (D's noise grows with the steps, a fall faster): a threshold
    # under the least step-2 move, doubled, holds that entity there.
    shift2 = torch.linalg.vector_norm(own[1]["boxes"][..., :2] - start[..., :2], dim=-1) * 32
    per_step = 0.75 * float(shift2[valid].min())
    stepwise = _model(generator=gen, hold_below=per_step)
    stepwise.load_state_dict(free.state_dict())
    with torch.no_grad():
        second = stepwise.rollout(image, 2)[1]
    assert (valid & (shift2 >= per_step) & second["held"]).any()
    assert torch.equal(second["held"], valid & (shift2 < 2 * per_step))

    # What a planner reads (opa predict's objects): which objects were held, beside their boxes.
    from opa.predict import Predictor

    frame = (image[0].permute(1, 2, 0) * 255).round().byte().numpy()
    objects = Predictor(everything, 32).predict(frame, steps=1).objects[0]
    assert objects and all(o["held"] for o in objects)
    assert all("held" not in o for o in Predictor(free, 32).predict(frame, steps=1).objects[0])


def test_hold_below_needs_the_input_frame_to_measure_motion_from():
    import pytest

    with pytest.raises(ValueError, match="copy_from"):
        ModelConfig(hold_below=1.0, copy_from="previous")
    with pytest.raises(ValueError, match="at least 0"):
        ModelConfig(hold_below=-1.0, copy_from="input")


# ---- evaluation and opa predict: the guarded model, and the model as trained beside it ----------------------

def _losing_model(guard: bool) -> OPA:
    """A model whose G changes every frame; with ``guard`` its validation said step 1 loses to copy-last."""
    model = _model()
    for p in model.generator.parameters():
        torch.nn.init.normal_(p, std=0.2)
    better = torch.tensor([[0.8, 0.8, 0.9], [0.7, 0.8, 0.8]])
    model.set_fallback(torch.tensor([[1.2, 0.8, 0.9], [1.1, 0.7, 0.8]]) if guard else better, torch.ones(2, 3))
    return model


def _evaluate(model: OPA, data):
    from opa.data.clips import ClipConfig
    from opa.evaluation.loop import CopyLast, EvalConfig, evaluate

    cfg = EvalConfig(clips=ClipConfig(start=1, stride=2, context=1, horizon=3, size=32), split="train",
                     batch_size=4, lpips=False, samples=1)
    return evaluate({"opa": model, "copy-last": CopyLast()}, data, cfg, log=lambda m: None), cfg


def test_evaluation_scores_a_guarded_model_as_guarded_and_as_trained(tiny_sim, tmp_path):
    from opa.data.clips import ClipDataset, collate_clips
    from opa.evaluation.figures import write_figures
    from opa.evaluation.metrics import mse_per_step
    from opa.evaluation.tables import format_table
    from opa.report import metrics_table

    model = _losing_model(guard=True)
    (report, draw), cfg = _evaluate(model, tiny_sim)
    opa, copy = report["models"]["opa"], report["models"]["copy-last"]
    assert list(report["models"]) == ["opa", "copy-last"] and opa["guarded_steps"] == [1]
    # Step 1 guarded is copy-last exactly; the as-trained entry is the unguarded rollout's, on the same clips.
    assert opa["mse"]["per_step"][0]["mean"] == copy["mse"]["per_step"][0]["mean"]
    assert opa["mse_vs_copy_last"]["per_step"][0]["ratio"] == 1.0
    clips = collate_clips(list(ClipDataset(tiny_sim, "train", cfg.clips)))
    with torch.no_grad():
        own = model.rollout(clips["frames"][:, 0], 3, fallback=False)
    direct = mse_per_step(torch.stack([o["I_hat"] for o in own], 1).clamp(0, 1), clips["frames"][:, 1:]).mean(0)
    trained = opa["as_trained"]
    assert [s["mean"] for s in trained["mse"]["per_step"]] == pytest.approx(direct.tolist(), rel=1e-6)
    assert trained["mse"]["per_step"][0]["mean"] != opa["mse"]["per_step"][0]["mean"]
    assert trained["mse"]["per_step"][1:] == opa["mse"]["per_step"][1:]  # unguarded steps: one and the same
    ratio = trained["mse_vs_copy_last"]["per_step"][0]["ratio"]
    assert ratio == pytest.approx(direct[0].item() / copy["mse"]["per_step"][0]["mean"], rel=1e-6)
    assert {"psnr", "ssim", "sharpness"} <= set(trained) and "objects" not in trained and "objects" in opa

    table = format_table(report)
    for row in ("| opa | MSE |", "| opa (as trained) | MSE |", "| opa (as trained) | SSIM |",
                "| opa | MSE / copy-last | 1.000 ± 0.000 |", "| opa (as trained) | MSE / copy-last |"):
        assert row in table, row
    line = "opa: step(s) 1 are the input frame, guarded"
    assert line in table and line in metrics_table(report)
    assert "opa (as trained)" in draw["frames"]
    assert write_figures(tmp_path, report, draw)


def test_evaluation_of_a_model_that_guards_no_step_has_no_extra_row(tiny_sim):
    from opa.evaluation.tables import format_table

    (report, draw), _ = _evaluate(_losing_model(guard=False), tiny_sim)
    opa = report["models"]["opa"]
    assert "as_trained" not in opa and "guarded_steps" not in opa and list(draw["frames"]) == ["opa", "copy-last"]
    assert "as trained" not in format_table(report) and "guarded" not in format_table(report)


def test_opa_predict_says_and_records_the_guarded_steps(tmp_path):
    import json

    from opa.predict import Predictor, write_prediction

    frame = (_image()[0].permute(1, 2, 0) * 255).round().byte().numpy()
    said: list[str] = []
    pred = Predictor(_losing_model(guard=True), 32).predict(frame, steps=3, log=said.append)
    assert pred.guarded_steps == [1] and np.array_equal(pred.frames[0], frame)
    assert not np.array_equal(pred.frames[1], frame)
    assert sum("step(s) 1: the input frame" in m for m in said) == 1
    write_prediction(tmp_path, pred)
    assert json.loads((tmp_path / "objects.json").read_text())["guarded_steps"] == [1]
    assert Predictor(_losing_model(guard=False), 32).predict(frame, steps=3).to_json()["guarded_steps"] == []
