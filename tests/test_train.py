"""opa train: the joint objective learns, checkpoints resume exactly, bad losses stop the run."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from opa import config as config_lib
from opa.data.clips import ClipConfig, ClipDataset
from opa.model.opa import OPA
from opa.training import train as train_mod
from opa.training.train import TrainConfig, load_checkpoint, train

TINY = Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"


def _cfg(*overrides: str) -> TrainConfig:
    return config_lib.load(TrainConfig, TINY, list(overrides))


@pytest.fixture(scope="module")
def pretrained(tiny_labels, tmp_path_factory) -> Iterator[Path]:
    """A run whose segmenter was pre-trained first (no --segmenter), reused by the tests below."""
    out = tmp_path_factory.mktemp("opa_run")
    train(tiny_labels, out, _cfg(), log=lambda m: None)
    yield out
    shutil.rmtree(out, ignore_errors=True)


def test_train_writes_checkpoints_logs_images_and_validates(pretrained):
    out = pretrained
    assert (out / "pretrain-seg" / "segmenter.pt").is_file()  # pre-trained first, since none was given
    assert (out / "checkpoints" / "last.ckpt").is_file() and (out / "checkpoints" / "best.ckpt").is_file()
    header = (out / "logs" / "version_0" / "metrics.csv").read_text().splitlines()[0]
    for term in ("train/L", "train/L_pred", "train/L_con", "train/L_seg", "val/mse", "val/mse_copy_last",
                 "val/mse_step1", "val/mse_step2"):
        assert term in header
    assert list((out / "images").glob("val_epoch*.png"))
    assert list((out / "tensorboard").rglob("events.out.tfevents.*"))
    model = load_checkpoint(out / "checkpoints" / "best.ckpt")
    outs = model.rollout(torch.rand(1, 3, 64, 64), 2)
    assert len(outs) == 2 and outs[1]["I_hat"].shape == (1, 3, 64, 64)


def test_existing_run_needs_resume(pretrained, tiny_labels):
    with pytest.raises(ValueError, match="--resume"):
        train(tiny_labels, pretrained, _cfg(), log=lambda m: None)


def _dyn_params(ckpt: Path) -> torch.Tensor:
    sd = torch.load(ckpt, map_location="cpu", weights_only=False)["state_dict"]
    return torch.cat([v.flatten() for k, v in sorted(sd.items()) if k.startswith("model.dynamics.")])


def _weights(blob: dict, key: str, prefix: str = "model.") -> torch.Tensor:
    return torch.cat([v.flatten().float() for k, v in sorted(blob[key].items()) if k.startswith(prefix)])


def test_resume_continues_exactly_as_an_uninterrupted_run_and_hands_on_the_averaged_weights(
        pretrained, tiny_labels, tmp_path):
    seg = pretrained / "pretrain-seg" / "segmenter.pt"
    quiet = lambda m: None  # noqa: E731
    train(tiny_labels, tmp_path / "whole", _cfg("max_epochs=2", "optim.ema=0.5"), segmenter=seg, log=quiet)
    train(tiny_labels, tmp_path / "split", _cfg("max_epochs=1", "optim.ema=0.5"), segmenter=seg, log=quiet)
    train(tiny_labels, tmp_path / "split", _cfg("max_epochs=2", "optim.ema=0.5"), segmenter=seg, resume=True,
          log=quiet)
    whole, split = (torch.load(tmp_path / run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
                    for run in ("whole", "split"))
    # Both the averaged weights and the optimiser's own go on from the checkpoint as if never interrupted.
    for key in ("state_dict", "current_model_state"):
        assert torch.allclose(_weights(whole, key), _weights(split, key), atol=1e-6), key
    assert whole["ema"]["averaged"] == whole["global_step"]
    # What evaluation loads ("state_dict") is the average, not the last step's weights.
    average = _weights(whole, "state_dict", "model.dynamics.")
    assert not torch.allclose(average, _weights(whole, "current_model_state", "model.dynamics."))
    assert torch.allclose(_dyn_params(tmp_path / "whole" / "checkpoints" / "last.ckpt"), average)
    first = _dyn_params(pretrained / "checkpoints" / "last.ckpt")
    assert not torch.allclose(first, average)  # a second epoch did change the weights


def test_annealed_learning_rates_fall_to_zero_at_the_end_of_the_budget(pretrained, tiny_labels, tmp_path):
    seg = pretrained / "pretrain-seg" / "segmenter.pt"
    lrs = {}
    for anneal in (0.0, 0.5):
        out = tmp_path / f"anneal{anneal}"
        train(tiny_labels, out, _cfg("max_steps=6", "max_epochs=5", f"optim.anneal={anneal}", "optim.decay=1.0"),
              segmenter=seg, log=lambda m: None)
        blob = torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
        assert blob["global_step"] == 6
        lrs[anneal] = {g["name"]: g["lr"] for g in blob["optimizer_states"][0]["param_groups"]}
    cfg = _cfg().optim
    assert lrs[0.0]["dynamics"] == cfg.lr_dynamics and lrs[0.0]["generator"] == cfg.lr_generator
    assert lrs[0.5]["dynamics"] == 0.0 and lrs[0.5]["generator"] == 0.0


def test_nan_loss_stops_naming_the_term_and_keeps_the_checkpoint(pretrained, tiny_labels, tmp_path, monkeypatch):
    seg = pretrained / "pretrain-seg" / "segmenter.pt"
    train(tiny_labels, tmp_path, _cfg("max_epochs=1"), segmenter=seg, log=lambda m: None)
    ckpt = tmp_path / "checkpoints" / "last.ckpt"
    before = ckpt.read_bytes()
    real = OPA.losses

    def poisoned(self, frames, targets=None, gt=None, context=1):
        terms, outs = real(self, frames, targets, gt, context)
        terms["L_con"] = terms["L_con"] * float("nan")
        return terms, outs

    monkeypatch.setattr(OPA, "losses", poisoned)
    with pytest.raises(FloatingPointError, match="L_con"):
        train(tiny_labels, tmp_path, _cfg("max_epochs=2"), segmenter=seg, resume=True, log=lambda m: None)
    assert ckpt.read_bytes() == before


def test_min_score_keep_lowers_the_entity_threshold_to_where_the_segmenter_still_finds_what_moves():
    from opa.training.calibrate import candidates, choose_min_score

    assert candidates(0.9) == [0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.6, 0.55, 0.5] and candidates(0.3) == [0.3]
    # The 200-video quickstart's segmenter on its val split (docs/results.md): 0.79 found at 0.5, 0.56 at 0.9.
    found = {"0.9": 0.56, "0.85": 0.67, "0.8": 0.76, "0.75": 0.78, "0.7": 0.79, "0.65": 0.79, "0.6": 0.79,
             "0.55": 0.79, "0.5": 0.79}
    assert choose_min_score(found, 0.9, 0.85) == 0.8 and choose_min_score(found, 0.9, 0.7) == 0.9
    assert choose_min_score(found, 0.9, 1.0) == 0.7  # the highest that finds all it finds at all
    assert choose_min_score({}, 0.9, 0.85) == 0.9  # nothing measured: as set


def test_a_calibrated_min_score_is_what_the_run_saves_and_its_model_uses(pretrained, tiny_labels, tmp_path):
    from opa.training.calibrate import choose_min_score

    seg = pretrained / "pretrain-seg" / "segmenter.pt"
    messages = []
    train(tiny_labels, tmp_path, _cfg("max_epochs=1", "model.min_score=0.9", "model.min_score_keep=0.85"),
          segmenter=seg, log=messages.append)
    chosen = json.loads((tmp_path / "run.json").read_text())["min_score"]
    assert chosen["masks"] > 0 and chosen["chosen"] == choose_min_score(chosen["recall"], 0.9, 0.85)
    assert config_lib.load(TrainConfig, tmp_path / "config.yaml").model.min_score == chosen["chosen"]
    assert load_checkpoint(tmp_path / "checkpoints" / "last.ckpt").cfg.min_score == chosen["chosen"]
    assert any(m.startswith(f"model.min_score {chosen['chosen']} (from 0.9)") for m in messages)


def test_tiny_model_overfits_one_clip(tiny_labels):
    """Ten-fold drop of L on one clip; the image term L_pred must fall too, not only L_seg."""
    torch.manual_seed(0)
    cfg = _cfg()
    model = OPA(cfg.model)
    labels = tiny_labels / "labels" / "pseudo_train.json"
    ds = ClipDataset(tiny_labels, "train", ClipConfig(size=64, start=2, stride=2, context=1, horizon=1),
                     labels=labels)
    item = next(ds[i] for i in range(len(ds)) if ds[i]["targets"][0]["boxes"].shape[0])
    frames, targets = item["frames"][None], [[t] for t in item["targets"]]
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    first = None
    for step in range(80):
        terms, _ = model.losses(frames, targets)
        if first is None:
            first = {k: float(v) for k, v in terms.items()}
        opt.zero_grad()
        terms["L"].backward()
        opt.step()
        if float(terms["L"]) < first["L"] / 10 and float(terms["L_pred"]) < 0.8 * first["L_pred"]:
            break
    assert float(terms["L"]) < first["L"] / 10, (first, {k: float(v) for k, v in terms.items()})
    assert float(terms["L_pred"]) < 0.8 * first["L_pred"]


def test_two_processes_on_gloo(pretrained, tiny_labels, tmp_path):
    """--devices 2 runs DDP over two CPU processes without code changes."""
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "opa.cli", "train", str(tiny_labels), "--config", str(TINY), "--out", str(out),
           "--segmenter", str(pretrained / "pretrain-seg" / "segmenter.pt"),
           "devices=2", "strategy=ddp", "accelerator=cpu", "max_steps=1"]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    assert (out / "checkpoints" / "last.ckpt").is_file()


def test_a_frozen_segmenter_stays_as_it_was_through_joint_steps_batchnorm_included():
    from opa.model.dynamics import DynamicsConfig
    from opa.model.opa import OPA, ModelConfig
    from opa.segmenter.model import SegmenterConfig

    def tensors(model):
        return {k: v.clone() for k, v in model.segmenter.state_dict().items()}

    images = torch.rand(2, 3, 64, 64)
    box = torch.tensor([[10.0, 10.0, 30.0, 30.0]])
    mask = torch.zeros(1, 64, 64, dtype=torch.uint8)
    mask[0, 10:30, 10:30] = 1
    targets = [{"boxes": box, "masks": mask}] * 2
    changed = {}
    for frozen in (False, True):
        torch.manual_seed(0)
        cfg = ModelConfig(segmenter=SegmenterConfig(backbone="resnet18", init="none", image_size=64),
                          dynamics=DynamicsConfig(feature_channels=256), entities=2, freeze_segmenter=frozen)
        model = OPA(cfg, load_init=False).train()  # Lightning trains in train mode
        before = tensors(model)
        _, seg = model.source.encode(images, targets)
        # The oracle's patches: RoIAlign of the segmenter's features at the true boxes.
        gt = {"boxes": box.expand(2, 1, 1, 4), "masks": mask.float().expand(2, 1, 1, 64, 64),
              "visible": torch.ones(2, 1, 1, dtype=torch.bool), "valid": torch.ones(2, 1, dtype=torch.bool)}
        model.encode_gt(images, gt)
        changed[frozen] = [k for k, v in tensors(model).items() if not torch.equal(v, before[k])]
        assert bool(seg) != frozen  # L_seg only for a segmenter that trains
        assert model.segmenter.training != frozen
    assert any("running_mean" in k for k in changed[False])  # a train-mode pass moves BatchNorm's statistics
    assert changed[True] == []


# Options tried, measured and not adopted (docs/results.md), removed with their code: naming one is an error.
REMOVED = ["model.loss.ssim=0.1", "model.loss.seg_frames=all", "model.dynamics.step_input=3",
           "model.dynamics.context=masks", "model.dynamics.context_scale=2.5", "model.dynamics.context_latent=16",
           "model.fit_motion=true", "model.motion_grid=[0.0,1.0]", "model.target_min_score=0.5", "staged.flip=0.5",
           "model.generator.pixel_size=56", "model.generator.footprint_grow=1",
           "model.generator.inpaint_method=ns"]
REMOVED_VALUES = ["model.dynamics.interaction=mean", "model.dynamics.interaction=graph",
                  "model.generator.appearance=features+pixels", "model.generator.mask_edges=footprint",
                  "model.generator.mask_edges=guided+footprint", "model.generator.fill=inpaint+psi"]


@pytest.mark.parametrize("override", REMOVED + REMOVED_VALUES)
def test_a_removed_option_is_refused_by_name(override):
    key, value = override.split("=", 1)
    with pytest.raises(config_lib.ConfigError) as err:
        config_lib.load(TrainConfig, None, [override])
    said = str(err.value)
    if override in REMOVED:
        assert "unknown key" in said and key in said
    else:
        assert key in said and repr(value) in said


def test_with_max_steps_max_epochs_does_not_end_a_run_before_its_steps(tiny_labels, tmp_path):
    # A preset's max_epochs (cpu.yaml: 200) once ended a 4000-step SimVP at 2800 steps: steps are the budget.
    out = tmp_path / "simvp"
    train(tiny_labels, out, _cfg("method=simvp", "max_steps=7", "max_epochs=1", "log_images=0"), log=lambda m: None)
    blob = torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    info = json.loads((out / "run.json").read_text())
    assert blob["global_step"] == 7 and blob["epoch"] >= 1  # more than the one epoch max_epochs allowed
    assert info["steps"] == 7 and "cut_short" not in info
