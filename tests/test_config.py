"""Configs: defaults < YAML file < flags < key=value, typed, typos rejected by name."""
from __future__ import annotations

from pathlib import Path

import pytest

from opa import config as config_lib
from opa.config import ConfigError
from opa.data.importers import ImportConfig
from opa.data.sim.simulate import SimConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_file_then_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("videos: 7\nlook: hard\n")
    cfg = config_lib.load(SimConfig, path, ["videos=9", "seed=3"])
    assert (cfg.videos, cfg.look, cfg.seed, cfg.size) == (9, "hard", 3, 224)


def test_unknown_key_and_wrong_type_are_errors_naming_the_key(tmp_path):
    with pytest.raises(ConfigError, match="unknown key.*vidoes"):
        config_lib.load(SimConfig, None, ["vidoes=3"])
    with pytest.raises(ConfigError, match="videos: expected an integer"):
        config_lib.load(SimConfig, None, ["videos=many"])
    with pytest.raises(ConfigError, match="look"):
        config_lib.load(SimConfig, None, ["look=medium"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("size: [1, 2\n")
    with pytest.raises(ConfigError, match="bad.yaml"):
        config_lib.load(SimConfig, bad)
    with pytest.raises(ConfigError, match="not found"):
        config_lib.load(SimConfig, tmp_path / "missing.yaml")


def test_saved_config_loads_back_equal(tmp_path):
    cfg = config_lib.load(ImportConfig, None, ["size=112", "every=2"])
    config_lib.save(cfg, tmp_path / "import.yaml")
    assert config_lib.load(ImportConfig, tmp_path / "import.yaml") == cfg


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("simulate*.yaml")), ids=lambda p: p.name)
def test_shipped_simulate_configs_load(path):
    cfg = config_lib.load(SimConfig, path)
    assert isinstance(cfg, SimConfig)


def test_default_config_file_matches_code_defaults():
    assert config_lib.load(SimConfig, CONFIGS / "simulate.yaml") == SimConfig()


@pytest.mark.parametrize("amx", [False, True])
def test_auto_precision_is_bf16_only_where_the_cpu_has_bfloat16_units(monkeypatch, amx):
    # On a CPU without AMX / AVX512-BF16 PyTorch emulates bfloat16 and a bf16 step is 2.4 x slower.
    import torch

    from opa.training.config import TrainConfig

    from opa.runtime import with_machine_precision

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    cfg = config_lib.load(TrainConfig, Path(__file__).parents[1] / "configs" / "cpu.yaml")
    assert (cfg.precision, cfg.staged.cache.bf16, cfg.pretrain.precision) == ("auto", "auto", "auto")
    said: list[str] = []
    out = with_machine_precision(cfg, said.append)
    want = "bf16-mixed" if amx else "32-true"
    assert (out.precision, out.staged.cache.bf16, out.pretrain.precision) == (want, amx, want)
    assert len(said) == 1 and want in said[0]
    # What a run saves loads back as it ran; a stated precision is left alone, and nothing is said.
    assert config_lib.load(TrainConfig, None, [f"precision={want}"]).precision == want
    said.clear()
    fixed = config_lib.load(TrainConfig, None, ["precision=32-true", "staged.cache.bf16=true"])
    assert with_machine_precision(fixed, said.append) == fixed and not said


@pytest.mark.parametrize("name", ["cpu.yaml", "paper.yaml", "tiny.yaml", "pretrain-seg-cpu.yaml",
                                  "pretrain-seg-paper.yaml", "quickstart.yaml"])
def test_shipped_run_configs_load_with_what_they_promise(name):
    # A key renamed in code must not leave a shipped config that only fails when someone runs it.
    from opa.quickstart import QuickstartConfig
    from opa.segmenter.config import PretrainSegConfig
    from opa.training.config import TrainConfig

    kind = QuickstartConfig if name == "quickstart.yaml" else PretrainSegConfig if name.startswith("pretrain") \
        else TrainConfig
    cfg = config_lib.load(kind, CONFIGS / name)
    if name == "paper.yaml":  # the paper's joint schedule, ResNet-50-FPN from COCO
        assert cfg.schedule == "joint" and cfg.model.segmenter.backbone == "resnet50"
    if name == "cpu.yaml":
        assert cfg.schedule == "staged" and cfg.precision == "auto" and cfg.max_minutes == 15
    if name == "quickstart.yaml":  # every stage has a wall-time bound, pre-training included
        assert cfg.pretrain.max_minutes and cfg.opa_minutes and cfg.oracle_minutes and cfg.nofactor_minutes
        assert cfg.simvp_minutes == cfg.nofactor_minutes and "simvp" in cfg.baselines  # equal baseline budgets
