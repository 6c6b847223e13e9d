"""One source of defaults: the presets ship in the package, and the quickstart reads the CPU presets rather than a
hand copy of them (so the two cannot drift)."""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from opa import config as config_lib
from opa.config import PRESETS, ConfigError
from opa.quickstart import QuickstartConfig
from opa.segmenter.config import PretrainSegConfig
from opa.training.config import TrainConfig

ROOT = Path(__file__).resolve().parents[1]


def _differ(a: dict, b: dict, prefix: str = "") -> set[str]:
    """The dotted keys whose values differ between two config dicts."""
    out = set()
    for k in set(a) | set(b):
        if isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
            out |= _differ(a[k], b[k], f"{prefix}{k}.")
        elif a.get(k) != b.get(k):
            out.add(prefix + k)
    return out


def test_the_quickstarts_training_is_the_cpu_config():
    quick = config_lib.to_dict(QuickstartConfig().train)
    cpu = config_lib.to_dict(config_lib.load(TrainConfig, ROOT / "configs" / "cpu.yaml"))
    # Only what the quickstart sets itself: the CPU, a budget per method (*_minutes), and no pre-training section
    # (it pre-trains in its own stage and always hands train the segmenter).
    assert {k.split(".")[0] for k in _differ(quick, cpu)} <= {"accelerator", "max_minutes", "pretrain"}
    assert quick["accelerator"] == "cpu" and quick["max_minutes"] is None
    assert quick["model"] == cpu["model"] and quick["staged"] == cpu["staged"] and quick["clips"] == cpu["clips"]


def test_the_quickstarts_pretraining_is_the_cpu_pretraining_with_a_safety_net():
    quick = config_lib.to_dict(QuickstartConfig().pretrain)
    seg_cpu = config_lib.to_dict(config_lib.load(PretrainSegConfig, ROOT / "configs" / "pretrain-seg-cpu.yaml"))
    raw = yaml.safe_load((PRESETS / "quickstart.yaml").read_text())["pretrain"]
    assert raw["include"] == "pretrain-seg-cpu.yaml"
    # Every difference is one written in quickstart.yaml's pretrain section; nothing else is a copy.
    written = {f"{k}.{kk}" if isinstance(v, dict) else k for k, v in raw.items() if k != "include"
               for kk in (v if isinstance(v, dict) else [None])}
    assert _differ(quick, seg_cpu) <= written
    assert quick["segmenter"] == seg_cpu["segmenter"]
    # Bounded by steps, so a seed names one segmenter; the time bound is only a safety net.
    assert quick["schedule"] == "steps" and quick["max_minutes"] is not None


def test_the_cpu_configs_agree_with_each_other():
    cpu = config_lib.load(TrainConfig, ROOT / "configs" / "cpu.yaml")
    seg_cpu = config_lib.load(PretrainSegConfig, ROOT / "configs" / "pretrain-seg-cpu.yaml")
    assert cpu.pretrain == seg_cpu  # cpu.yaml includes it rather than repeating it
    assert cpu.model.segmenter == seg_cpu.segmenter  # OPA's segmenter is the one pre-training trains


def test_the_two_context_frame_preset_is_the_cpu_config_with_two_frames_and_the_relational_d():
    two = config_lib.to_dict(config_lib.load(TrainConfig, "cpu-context2.yaml"))
    cpu = config_lib.to_dict(config_lib.load(TrainConfig, "cpu.yaml"))
    frames = {"clips.context", "val_clips.context", "val_clips.start", "model.movers", "model.dynamics.velocity",
              "model.dynamics.inertia"}
    # and the relational D's dynamics stage (the attention is cpu.yaml's): with two frames the best on the own look on both kinds of CPU
    relational = {"model.dynamics.reduce", "model.dynamics.width", "model.loss.pred_trains_dynamics",
                  "model.loss.box_loss", "model.loss.con_box", "staged.dynamics_share"}
    assert _differ(two, cpu) == frames | relational
    # both Ds attend over the entities (the one-frame preset without a dynamics stage)
    assert two["model"]["dynamics"]["interaction"] == cpu["model"]["dynamics"]["interaction"] == "attention"
    assert cpu["staged"]["dynamics_share"] == 0
    # D is look-blind in both (masks read, features carried)
    assert two["model"]["dynamics"]["inputs"] == cpu["model"]["dynamics"]["inputs"] == "mask"
    assert two["model"]["dynamics"]["features"] == cpu["model"]["dynamics"]["features"] == "carry"
    # the learning-rate anneal is cpu.yaml's: it covers stage 1, after the dynamics stage's half
    assert two["optim"]["anneal"] == cpu["optim"]["anneal"] > 0
    # the input frame (and so the predicted frames 6, 8, 10) stays the one-frame preset's
    v = two["val_clips"]
    assert v["start"] + (v["context"] - 1) * v["stride"] == cpu["val_clips"]["start"] == 4


def test_the_cpu_cache_window_leaves_the_quickstarts_videos_whole():
    """staged.cache.window spreads the cache over long recordings only: every frame the CPU presets' clips read
    of one of the quickstart's videos stays cached."""
    from opa.data.store import VideoRecord
    from opa.training.cache import cached_frames, motion_window
    from opa.training.train import cache_every, cached_clips

    frames = QuickstartConfig().simulate.frames
    for preset in ("cpu.yaml", "cpu-context2.yaml"):
        cfg = config_lib.load(TrainConfig, preset)
        assert cfg.staged.cache.window > 0
        video = VideoRecord(name="v", split="train", num_frames=frames, height=224, width=224, has_gt=False)
        read = cached_frames(video, cache_every(cfg), cached_clips(cfg)["train"])
        assert motion_window(read, cfg.staged.cache.window, {f: float(f) for f in read}) == read


def test_movers_with_a_moving_camera_is_refused():
    with pytest.raises(ValueError, match="model.movers=false or model.camera=still"):
        config_lib.load(TrainConfig, "cpu-context2.yaml", ["model.camera=affine", "model.copy_from=input"])


def test_the_quickstart_file_is_the_quickstarts_defaults():
    assert config_lib.load(QuickstartConfig, ROOT / "configs" / "quickstart.yaml") == QuickstartConfig()


def test_presets_ship_in_the_package_and_are_found_by_name(tmp_path, monkeypatch):
    assert (ROOT / "configs").resolve() == PRESETS  # the repository's configs/ is the package's
    assert PRESETS.parent == Path(config_lib.__file__).resolve().parent
    assert 'opa = ["configs/*.yaml"]' in (ROOT / "pyproject.toml").read_text()  # package data
    monkeypatch.chdir(tmp_path)  # as an installed opa, away from the repository
    assert config_lib.load(TrainConfig, "cpu.yaml") == config_lib.load(TrainConfig, PRESETS / "cpu.yaml")
    with pytest.raises(ConfigError, match="not found"):
        config_lib.load(TrainConfig, "no-such-preset.yaml")


def test_include_comes_first_and_the_including_keys_override(tmp_path):
    (tmp_path / "base.yaml").write_text("steps: 10\nlr: 0.5\nself_train: {score: 0.9, every: 3}\n")
    (tmp_path / "mine.yaml").write_text("include: base.yaml\nsteps: 20\nself_train: {every: 5}\n")
    cfg = config_lib.load(PretrainSegConfig, tmp_path / "mine.yaml")
    assert (cfg.steps, cfg.lr, cfg.self_train.score, cfg.self_train.every) == (20, 0.5, 0.9, 5)
    # A section may include a file, and a name not beside the file is looked up among the presets.
    (tmp_path / "train.yaml").write_text("pretrain: {include: pretrain-seg-cpu.yaml, steps: 7}\n")
    cfg = config_lib.load(TrainConfig, tmp_path / "train.yaml")
    assert cfg.pretrain.steps == 7 and cfg.pretrain.segmenter.backbone == "resnet18"
    (tmp_path / "loop.yaml").write_text("include: loop.yaml\n")
    with pytest.raises(ConfigError, match="includes itself"):
        config_lib.load(TrainConfig, tmp_path / "loop.yaml")
    (tmp_path / "lost.yaml").write_text("include: nowhere.yaml\n")
    with pytest.raises(ConfigError, match="nowhere.yaml: no such file"):
        config_lib.load(TrainConfig, tmp_path / "lost.yaml")
