"""Model files: every wrong file is one line saying what it is, exports predict as the checkpoint does,
checkpoints survive a kill in the middle of being written, and reading a model needs no training loop."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from opa import config as config_lib
from opa.training.checkpoint import checkpoint_of, load_checkpoint, load_segmenter, load_segmenter_weights
from opa.cli import main
from opa.io import atomic_torch_save, read_json, write_image
from opa.model.opa import OPA
from opa.predict import Predictor
from opa.segmenter.config import PretrainSegConfig
from opa.runtime import RunConfig
from opa.training.config import TrainConfig
from opa.segmenter.model import build_segmenter
from opa.engine import PAUSE_ENV, AtomicCheckpointIO

TINY = Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"
QUIET = lambda m: None  # noqa: E731
JOINT = ("schedule=joint", "log_images=0")


def _cfg(*overrides: str) -> TrainConfig:
    return config_lib.load(TrainConfig, TINY, list(overrides))


@pytest.fixture(scope="module")
def seg_dir(tmp_path_factory) -> Iterator[Path]:
    """A pre-training folder as opa pretrain-seg leaves it: segmenter.pt (random weights: nothing here needs
    a good segmenter) and a checkpoint of the pre-training in checkpoints/last.ckpt, laid out as Lightning's."""
    from opa.segmenter.pretrain import SegmenterModule

    out = tmp_path_factory.mktemp("pretrain-seg")
    seg_cfg = _cfg().model.segmenter
    torch.manual_seed(0)
    seg = build_segmenter(seg_cfg)
    torch.save({"config": config_lib.to_dict(seg_cfg), "state_dict": seg.state_dict()}, out / "segmenter.pt")
    module = SegmenterModule(PretrainSegConfig(segmenter=seg_cfg))
    (out / "checkpoints").mkdir()
    torch.save({"epoch": 0, "global_step": 2, "pytorch-lightning_version": "2.6.6", "state_dict": module.state_dict(),
                "loops": {}, "callbacks": {}, "optimizer_states": [], "lr_schedulers": [], "hparams_name": None,
                "hyper_parameters": dict(module.hparams)}, out / "checkpoints" / "last.ckpt")
    yield out
    shutil.rmtree(out, ignore_errors=True)


@pytest.fixture(scope="module")
def run(tiny_labels, seg_dir, tmp_path_factory) -> Iterator[Path]:
    out = tmp_path_factory.mktemp("run")
    train_quietly(tiny_labels, out, _cfg(*JOINT, "max_steps=1"), segmenter=seg_dir / "segmenter.pt")
    yield out
    shutil.rmtree(out, ignore_errors=True)


def train_quietly(*args, **kwargs):
    from opa.training.train import train

    return train(*args, log=kwargs.pop("log", QUIET), **kwargs)


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


# ---- A: --segmenter ----------------------------------------------------------------------

def test_segmenter_argument_of_the_wrong_kind_is_one_line_naming_the_file(run, seg_dir, tiny_labels, tmp_path,
                                                                          capsys):
    png = write_image(tmp_path / "frame.png", np.zeros((8, 8, 3), np.uint8))
    damaged = tmp_path / "damaged.pt"
    damaged.write_bytes((seg_dir / "segmenter.pt").read_bytes()[: 1 << 20])
    # A run whose segmenter sits in its pretrain-seg folder, as when opa train pre-trained it.
    (run / "pretrain-seg").mkdir(exist_ok=True)
    shutil.copy(seg_dir / "segmenter.pt", run / "pretrain-seg" / "segmenter.pt")
    cases = {
        png: "frame.png: a PNG image, not a segmenter",
        damaged: "damaged.pt: a damaged or truncated file",
        run / "checkpoints" / "last.ckpt":
            f"last.ckpt: an opa train checkpoint, not a segmenter; pass {run / 'pretrain-seg' / 'segmenter.pt'}",
        seg_dir / "checkpoints" / "last.ckpt":
            f"an opa pretrain-seg checkpoint (the segmenter's training state), not a segmenter; "
            f"pass {seg_dir / 'segmenter.pt'}",
    }
    for k, (bad, said) in enumerate(cases.items()):
        rc = main(["train", str(tiny_labels), "--config", str(TINY), "--out", str(tmp_path / f"x{k}"),
                   "--segmenter", str(bad), "max_steps=1"])
        assert rc == 2
        err = _one_line_error(capsys)
        assert err.startswith(f"opa train: error: {bad}") and said in err, err


def test_segmenter_folder_means_its_segmenter_pt(seg_dir):
    torch.manual_seed(1)
    model = OPA(_cfg().model)
    assert load_segmenter_weights(model, seg_dir) == seg_dir / "segmenter.pt"
    saved = torch.load(seg_dir / "segmenter.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(v, saved[k]) for k, v in model.segmenter.state_dict().items())



def test_a_segmenter_with_other_head_widths_is_refused_naming_the_setting(tmp_path):
    # Pre-training with the CPU preset's narrow heads and training a model whose config keeps torchvision's:
    # the error says which setting differs and what to set, and with it set the weights load.
    narrow = dataclasses.replace(_cfg().model.segmenter, box_head_width=64, mask_head_width=32)
    seg = build_segmenter(narrow)
    torch.save({"config": config_lib.to_dict(narrow), "state_dict": seg.state_dict()}, tmp_path / "segmenter.pt")
    with pytest.raises(ValueError, match=r"segmenter box_head_width is 64 but the model config says 1024 "
                                         r"\(set model.segmenter.box_head_width=64\)"):
        load_segmenter_weights(OPA(_cfg().model), tmp_path / "segmenter.pt")
    model = OPA(_cfg("model.segmenter.box_head_width=64", "model.segmenter.mask_head_width=32").model)
    load_segmenter_weights(model, tmp_path / "segmenter.pt")
    assert model.segmenter.model.roi_heads.box_head.fc6.out_features == 64
    assert all(torch.equal(v, seg.state_dict()[k]) for k, v in model.segmenter.state_dict().items())


def test_a_segmenter_of_the_other_norm_is_refused_naming_it(tmp_path):
    # A segmenter.pt pre-trained before the CPU presets' norm affine (BatchNorm, written without the setting) and
    # a model built with the preset's: the error names the setting to use, not a list of missing keys.
    batch = dataclasses.replace(_cfg().model.segmenter, init="none")
    saved = {k: v for k, v in config_lib.to_dict(batch).items() if k != "norm"}
    torch.save({"config": saved, "state_dict": build_segmenter(batch).state_dict()}, tmp_path / "segmenter.pt")
    with pytest.raises(ValueError, match=r"segmenter norm is 'batch' but the model config says 'affine' "
                                         r"\(set model.segmenter.norm=batch\)"):
        load_segmenter_weights(OPA(_cfg("model.segmenter.init=none", "model.segmenter.norm=affine").model),
                               tmp_path / "segmenter.pt")


def test_a_segmenter_pt_loads_alone_with_its_own_settings_and_anything_else_is_refused(seg_dir, tmp_path):
    # diagnostics/segmenter_ap.py scores a segmenter.pt on any data set, with no model config to fit it into.
    narrow = dataclasses.replace(_cfg().model.segmenter, box_head_width=64, mask_head_width=32)
    seg = build_segmenter(narrow)
    torch.save({"config": config_lib.to_dict(narrow), "state_dict": seg.state_dict()}, tmp_path / "segmenter.pt")
    loaded = load_segmenter(tmp_path)
    assert loaded.cfg == narrow and not loaded.training
    assert all(torch.equal(v, seg.state_dict()[k]) for k, v in loaded.state_dict().items())
    with pytest.raises(ValueError, match=f"pass {seg_dir / 'segmenter.pt'}"):
        load_segmenter(seg_dir / "checkpoints" / "last.ckpt")

# ---- B: warnings and messages ----------------------------------------------------------

def test_pseudo_labels_without_masks_warn_and_a_segmenter_folder_trains(tiny_labels, seg_dir, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(tiny_labels, data)
    labels = data / "labels" / "pseudo_train.json"
    coco = read_json(labels)
    labels.write_text(json.dumps({**coco, "annotations": []}))
    said: list[str] = []
    train_quietly(data, tmp_path / "run", _cfg(*JOINT, "max_steps=1"), segmenter=seg_dir, log=said.append)
    warnings = [m for m in said if m.startswith("warning:")]
    assert len(warnings) == 1 and str(labels) in warnings[0] and "no pseudo masks" in warnings[0], said
    assert read_json(tmp_path / "run" / "run.json")["segmenter"] == str((seg_dir / "segmenter.pt").resolve())
    said.clear()
    train_quietly(tiny_labels, tmp_path / "ok", _cfg(*JOINT, "max_steps=1"), segmenter=seg_dir, log=said.append)
    assert not [m for m in said if m.startswith("warning:")]


def test_ctrl_c_in_train_says_how_to_resume(seg_dir, tiny_labels, tmp_path, capsys, monkeypatch):
    from opa.training import train as train_mod

    def interrupted(self, batch, batch_idx):
        raise KeyboardInterrupt

    monkeypatch.setattr(train_mod.OPAModule, "training_step", interrupted)
    handler = signal.getsignal(signal.SIGINT)  # Lightning ignores SIGINT once interrupted; give it back
    try:
        rc = main(["train", str(tiny_labels), "--config", str(TINY), "--out", str(tmp_path / "run"),
                   "--segmenter", str(seg_dir), "max_steps=2", *JOINT])
    finally:
        signal.signal(signal.SIGINT, handler)
    assert rc == 130
    err = capsys.readouterr().err
    assert "opa train: interrupted; add --resume to the same command to continue" in err, err


def test_pretrain_seg_files_given_as_a_model_say_what_they_are(seg_dir, tiny_labels, tmp_path, capsys):
    png = write_image(tmp_path / "in.png", np.zeros((64, 64, 3), np.uint8))
    for given in (seg_dir / "checkpoints" / "last.ckpt", seg_dir):
        for argv in (["evaluate", str(tiny_labels), "--checkpoint", str(given), "--no-lpips", "--out", str(tmp_path)],
                     ["predict", str(given), str(png), "--out", str(tmp_path / "pred")]):
            assert main(argv) == 2
            err = _one_line_error(capsys)
            assert (f"last.ckpt: an opa pretrain-seg checkpoint (the segmenter's training state), not a trained "
                    f"model" in err and f"--segmenter {seg_dir / 'segmenter.pt'}" in err), err
            assert "unknown key" not in err
    assert main(["predict", str(seg_dir / "segmenter.pt"), str(png), "--out", str(tmp_path / "pred")]) == 2
    assert "segmenter.pt: a segmenter (opa pretrain-seg's segmenter.pt), not a trained model" in _one_line_error(capsys)
    assert main(["predict", str(png), str(png), "--out", str(tmp_path / "pred")]) == 2
    assert "in.png: a PNG image, not a checkpoint" in _one_line_error(capsys)


# ---- C: one reader below training and evaluation ----------------------------------------

def test_reading_models_imports_no_training_loop():
    code = ("import sys, opa.training.checkpoint, opa.evaluation.run, opa.predict\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('lightning', 'pytorch_lightning')\n"
            "       or m in ('opa.training.train', 'opa.segmenter.pretrain')]\n"
            "print(bad); sys.exit(1 if bad else 0)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr[-2000:]


def test_one_run_section_and_old_flat_configs_still_load(tmp_path):
    assert issubclass(TrainConfig, RunConfig) and issubclass(PretrainSegConfig, RunConfig)
    old = tmp_path / "config.yaml"  # as opa train wrote it before the shared section: the keys are flat
    old.write_text("method: opa\nseed: 5\nnum_workers: 1\naccelerator: cpu\ndevices: 1\nstrategy: auto\n"
                   "precision: 32-true\npretrain: {seed: 2, accelerator: cpu, steps: 3}\n")
    cfg = config_lib.load(TrainConfig, old)
    assert (cfg.seed, cfg.num_workers, cfg.accelerator, cfg.pretrain.seed, cfg.pretrain.steps) == (5, 1, "cpu", 2, 3)


# ---- D: opa export -------------------------------------------------------------------------

def test_export_is_small_and_predicts_as_the_checkpoint_does(run, tiny_labels, tmp_path, capsys):
    f32, f16 = tmp_path / "model.pt", tmp_path / "model16.pt"
    assert main(["export", str(run), "--out", str(f32)]) == 0
    assert main(["export", str(run), "--out", str(f16), "--half"]) == 0
    assert "model16.pt: the opa model in float16" in capsys.readouterr().out
    ckpt = checkpoint_of(run)
    blob = torch.load(f32, weights_only=True)
    assert blob["format"] == "opa-model" and "optimizer_states" not in blob and blob["method"] == "opa"
    assert f32.stat().st_size < ckpt.stat().st_size / 2 and f16.stat().st_size < 0.55 * f32.stat().st_size

    image = (np.random.default_rng(0).random((64, 64, 3)) * 255).astype(np.uint8)
    want = Predictor.from_checkpoint(run).predict(image, 2)
    got = Predictor.from_checkpoint(f32).predict(image, 2)
    assert np.array_equal(want.frames, got.frames) and want.objects == got.objects
    half = Predictor.from_checkpoint(f16).predict(image, 2)
    assert np.abs(half.frames.astype(int) - want.frames).max() <= 3

    png = write_image(tmp_path / "in.png", image)
    assert main(["predict", str(f16), str(png), "--steps", "2", "--out", str(tmp_path / "pred")]) == 0
    assert (tmp_path / "pred" / "pred_02.png").is_file()
    assert main(["evaluate", str(tiny_labels), "--checkpoint", str(f32), "--split", "train", "--start", "0",
                 "--stride", "1", "--horizon", "2", "--no-lpips", "--out", str(tmp_path / "ev")]) == 0
    assert "opa" in read_json(tmp_path / "ev" / "metrics.json")["models"]
    assert load_checkpoint(f16).method == "opa"


# ---- E: a kill in the middle of writing a checkpoint ----------------------------------------

def test_a_write_that_dies_leaves_the_old_checkpoint_and_the_next_clears_its_remains(tmp_path):
    path = tmp_path / "last.ckpt"
    AtomicCheckpointIO().save_checkpoint({"w": torch.zeros(3)}, path)
    before = path.read_bytes()

    class Dies:
        def __init__(self, f):
            self.f = f

        def write(self, data):
            self.f.write(data[: len(data) // 2])
            raise OSError("disk gone")

        def flush(self):
            pass

    with pytest.raises(OSError):
        atomic_torch_save({"w": torch.ones(1000)}, path, wrap=Dies)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]
    (tmp_path / ".last.ckpt.abc123.tmp").write_bytes(b"half")  # what a SIGKILL leaves behind
    AtomicCheckpointIO().save_checkpoint({"w": torch.ones(3)}, path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]
    assert torch.equal(torch.load(path, weights_only=True)["w"], torch.ones(3))


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_sigkill_while_writing_a_checkpoint_then_resume(seg_dir, tiny_labels, tmp_path):
    out, ckpts = tmp_path / "run", tmp_path / "run" / "checkpoints"
    train_quietly(tiny_labels, out, _cfg(*JOINT, "max_epochs=1"), segmenter=seg_dir)
    last = ckpts / "last.ckpt"
    good = {p.name: _digest(p) for p in ckpts.glob("*.ckpt")}
    steps = torch.load(last, weights_only=True, mmap=True)["global_step"]

    # Resume for more epochs in a subprocess whose checkpoint writes stop halfway; kill it there.
    cmd = [sys.executable, "-m", "opa.cli", "train", str(tiny_labels), "--config", str(TINY), "--out", str(out),
           "--segmenter", str(seg_dir), "--resume", "max_epochs=3", *JOINT]
    log = tmp_path / "killed.log"  # a file, not a pipe: a full pipe would stall the run before any write
    with open(log, "w") as sink:
        proc = subprocess.Popen(cmd, env={**os.environ, PAUSE_ENV: "300"}, stdout=sink, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 400
        partial: list[Path] = []
        while not partial and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
            partial = [p for p in ckpts.glob(".*.ckpt.*.tmp") if p.stat().st_size >= 1 << 20]
        assert partial, f"no checkpoint write paused (rc {proc.poll()}): {log.read_text()[-2000:]}"
        proc.send_signal(signal.SIGKILL)
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(60)
    assert proc.returncode == -signal.SIGKILL and "paused writing" in log.read_text()
    # The half-written file is a temporary one; the checkpoints on disk are the whole ones of before.
    assert {p.name: _digest(p) for p in ckpts.glob("*.ckpt")} == good
    assert partial[0].stat().st_size < last.stat().st_size / 2

    said: list[str] = []
    train_quietly(tiny_labels, out, _cfg(*JOINT, "max_epochs=2"), segmenter=seg_dir, resume=True, log=said.append)
    assert f"{last}: resuming" in said
    resumed = torch.load(last, weights_only=True, mmap=True)
    assert resumed["epoch"] == 1 and resumed["global_step"] == 2 * steps  # one more epoch after the good one
    assert not list(ckpts.glob(".*.tmp"))  # the killed write's remains are gone
    assert read_json(out / "run.json")["finished"]


def test_a_run_folder_names_its_best_checkpoint_or_its_last_when_asked(tmp_path):
    from opa.evaluation.run import resolve_models

    for run in ("opa", "nofactor"):
        (tmp_path / run / "checkpoints").mkdir(parents=True)
        for name in ("best", "last"):
            (tmp_path / run / "checkpoints" / f"{name}.ckpt").write_bytes(b"")
    assert checkpoint_of(tmp_path / "opa") == tmp_path / "opa" / "checkpoints" / "best.ckpt"
    assert checkpoint_of(tmp_path / "opa", "last") == tmp_path / "opa" / "checkpoints" / "last.ckpt"
    # opa evaluate prefer=last (the quickstart's): the model and its sibling baselines at their budgets' end
    specs = resolve_models(tmp_path / "opa", ["copy-last", "nofactor"], "last")
    assert specs["__main__"][1].name == specs["nofactor"][1].name == "last.ckpt"
    (tmp_path / "nofactor" / "checkpoints" / "last.ckpt").unlink()
    assert checkpoint_of(tmp_path / "nofactor", "last").name == "best.ckpt"  # no last: the best there is
