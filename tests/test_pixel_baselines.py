"""The pixel baselines start as copy-last, and simvp runs through train, resume, evaluate, predict, export, report."""
from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from opa import config as config_lib
from opa.training.checkpoint import load_checkpoint
from opa.cli import main
from opa.data.clips import ClipDataset, collate_clips
from opa.training.config import TrainConfig, build_model
from opa.baselines.simvp import SimVP

TINY = Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"
CPU = Path(__file__).resolve().parents[1] / "configs" / "cpu.yaml"


def _cfg(*overrides: str) -> TrainConfig:
    return config_lib.load(TrainConfig, TINY, list(overrides))


def _batch(root: Path, context: int = 1, horizon: int = 2) -> dict:
    from opa.data.clips import ClipConfig

    ds = ClipDataset(root, "train", ClipConfig(size=64, start=0, stride=1, context=context, horizon=horizon),
                     with_gt=True)
    return collate_clips([ds[0], ds[1]])


@pytest.mark.parametrize("method,context", [("nofactor", 1), ("nofactor-gt", 1), ("simvp", 1), ("simvp", 2)])
def test_untrained_pixel_baselines_predict_the_input_frame_exactly(tiny_sim, method, context):
    # Zero-initialised corrections: before any training each model is copy-last, bit for bit, at every step
    # (past simvp's horizon K too), so training starts from the baseline every model is scored against.
    torch.manual_seed(0)
    model = build_model(_cfg(f"method={method}", f"clips.context={context}")).eval()
    batch = _batch(tiny_sim, context)
    frames, c0 = batch["frames"], context - 1
    with torch.no_grad():
        if context > 1:
            outs = model.rollout(frames[:, c0], 4, batch["gt"], history=frames[:, :c0])
        else:
            outs = model.rollout(frames[:, 0], 4, batch["gt"])
    assert len(outs) == 4
    for o in outs:
        assert torch.equal(o["I_hat"], frames[:, c0])


def test_cpu_config_simvp_starts_as_copy_last_at_its_size():
    cfg = config_lib.load(TrainConfig, CPU, ["method=simvp"])
    model = build_model(cfg).eval()
    image = torch.rand(1, 3, cfg.clips.size, cfg.clips.size)
    with torch.no_grad():
        assert torch.equal(model.rollout(image, 3)[2]["I_hat"], image)


def test_nofactor_checkpoint_from_before_the_residual_decoder_says_retrain():
    model = build_model(_cfg("method=nofactor"))
    old = {k.replace("residual.", "decoder.", 1): v for k, v in model.state_dict().items()}
    with pytest.raises(RuntimeError, match="retrain"):
        model.load_state_dict(old)


@pytest.fixture(scope="module")
def simvp_run(tiny_sim, tmp_path_factory) -> Iterator[Path]:
    """simvp trained one epoch (2 steps) by `opa train --model simvp`, then resumed for a second."""
    out = tmp_path_factory.mktemp("simvp") / "simvp"
    args = ["train", str(tiny_sim), "--config", str(TINY), "--model", "simvp", "--out", str(out), "log_images=0"]
    assert main([*args, "max_epochs=1"]) == 0  # 2 steps
    first = load_checkpoint(out / "checkpoints" / "last.ckpt").state_dict()
    torch.save(first, out / "first.pt")  # the weights where the first run ended
    assert main([*args, "max_epochs=2", "--resume"]) == 0
    yield out
    shutil.rmtree(out.parent, ignore_errors=True)


def test_simvp_trains_checkpoints_and_resumes(simvp_run, tiny_sim):
    info = json.loads((simvp_run / "run.json").read_text())
    assert info["method"] == "simvp" and info["finished"] and info["steps"] == 4
    header = (simvp_run / "logs" / "version_0" / "metrics.csv").read_text().splitlines()[0]
    assert "train/L_pred" in header and "val/mse" in header
    model = load_checkpoint(simvp_run / "checkpoints" / "last.ckpt")
    assert isinstance(model, SimVP) and model.method == "simvp" and not model.needs_gt
    first = torch.load(simvp_run / "first.pt", weights_only=True)
    # The resumed run trained on from the first one's weights (2 more steps changed them).
    assert any(not torch.equal(first[k], v) for k, v in model.state_dict().items())
    # Trained, it is no longer copy-last: the correction learned something.
    image = _batch(tiny_sim)["frames"][:, 0]
    with torch.no_grad():
        assert not torch.equal(model.rollout(image, 1)[0]["I_hat"], image)


def test_simvp_is_evaluated_predicted_exported_and_reported(simvp_run, tiny_sim, tmp_path, capsys):
    ev = tmp_path / "ev"
    assert main(["evaluate", str(tiny_sim), "--checkpoint", str(simvp_run), "--baselines",
                 f"copy-last,mine={simvp_run}", "--split", "train", "--start", "0", "--stride", "1", "--horizon", "5",
                 "--no-lpips", "--out", str(ev)]) == 0
    rep = json.loads((ev / "metrics.json").read_text())
    assert list(rep["models"]) == ["simvp", "copy-last", "mine"]
    steps = rep["models"]["simvp"]["mse"]["per_step"]
    assert len(steps) == 5 and all(np.isfinite(s["mean"]) for s in steps)  # 5 steps from a K = 2 model
    assert rep["models"]["mine"]["mse"]["mean"] == pytest.approx(rep["models"]["simvp"]["mse"]["mean"])
    assert "simvp" in capsys.readouterr().out

    video = next((tiny_sim / "videos").iterdir())
    assert main(["predict", str(simvp_run), str(video), "--steps", "3", "--out", str(tmp_path / "pred")]) == 0
    assert len(list((tmp_path / "pred").glob("pred_*.png"))) == 3 and (tmp_path / "pred" / "prediction.gif").is_file()

    assert main(["export", str(simvp_run), "--out", str(tmp_path / "model.pt")]) == 0
    exported = load_checkpoint(tmp_path / "model.pt")
    trained = load_checkpoint(simvp_run / "checkpoints" / "last.ckpt")
    image = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(exported.rollout(image, 2)[1]["I_hat"], trained.rollout(image, 2)[1]["I_hat"])

    assert main(["report", str(simvp_run), "--out", str(tmp_path / "report.html")]) == 0
    capsys.readouterr()
    assert "simvp" in (tmp_path / "report.html").read_text()


def test_simvp_with_two_context_frames_reads_the_history(tiny_sim, tmp_path, monkeypatch):
    seen: list[int] = []
    real = SimVP.rollout

    def spy(self, image, steps, gt=None, history=None):
        seen.append(0 if history is None else history.shape[1])
        return real(self, image, steps, gt, history=history)

    monkeypatch.setattr(SimVP, "rollout", spy)
    out = tmp_path / "ctx"
    assert main(["train", str(tiny_sim), "--config", str(TINY), "--model", "simvp", "--out", str(out),
                 "clips.context=2", "val_clips.context=2", "max_steps=2", "log_images=0"]) == 0
    assert seen and set(seen) == {1}  # training steps and validation both gave it the frame before the input
    model = load_checkpoint(out / "checkpoints" / "last.ckpt")
    assert model.context == 2
    frames = _batch(tiny_sim, context=2)["frames"]
    with torch.no_grad():
        moved = model.rollout(frames[:, 1], 1, history=frames[:, :1])[0]["I_hat"]
        still = model.rollout(frames[:, 1], 1, history=frames[:, 1:2])[0]["I_hat"]
    assert not torch.equal(moved, still)  # what came before the input changes the prediction

    seen.clear()
    assert main(["evaluate", str(tiny_sim), "--checkpoint", str(out), "--baselines", "copy-last", "--split", "train",
                 "--start", "0", "--stride", "1", "--horizon", "2", "clips.context=2", "--no-lpips",
                 "--out", str(tmp_path / "ev")]) == 0
    assert seen and set(seen) == {1}  # opa evaluate hands it the context frame too
