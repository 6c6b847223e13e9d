"""Configs: defaults < YAML file < flags < key=value, typed, typos rejected by name."""
from __future__ import annotations

import dataclasses
import re
import typing
from pathlib import Path
from typing import Iterator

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
        # Steps are the budget; the minutes only a safety net above what the steps take there.
        assert cfg.schedule == "staged" and cfg.precision == "auto" and cfg.max_steps > 0 and cfg.max_minutes
    if name == "quickstart.yaml":  # every stage bounded by steps, with a wall-time safety net, pre-training included
        assert cfg.pretrain.schedule == "steps" and min(cfg.opa_steps, cfg.oracle_steps, cfg.nofactor_steps,
                                                        cfg.simvp_steps) > 0
        assert cfg.pretrain.max_minutes and cfg.opa_minutes and cfg.oracle_minutes and cfg.nofactor_minutes
        assert cfg.simvp_minutes == cfg.nofactor_minutes and "simvp" in cfg.baselines  # equal baseline budgets


def _option_keys(cls: type, documented_whole: set[type], seen: set[type], prefix: str = "") -> Iterator[str]:
    """The dotted key of every field of ``cls``, nested dataclasses walked. A nested dataclass documented under a
    heading of its own (``documented_whole``: TrainConfig's ``pretrain``) or already walked once (``val_clips``,
    the same keys as ``clips``) gives its own key only."""
    hints = typing.get_type_hints(cls)
    for field in dataclasses.fields(cls):
        key, tp = prefix + field.name, hints[field.name]
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            if tp in documented_whole or tp in seen:
                yield key
                continue
            seen.add(tp)
            yield from _option_keys(tp, documented_whole, seen, key + ".")
        else:
            yield key


def _documented_options(text: str) -> dict[str, set[str]]:
    """docs/commands.md's "Every option" part: each ``### ... (SomeConfig)`` heading's list items ``- `key` ...``."""
    part = text.split("\n## Every option", 1)
    assert len(part) == 2, 'docs/commands.md has no "## Every option" section'
    sections: dict[str, set[str]] = {}
    current = None
    for line in part[1].splitlines():
        if line.startswith("## "):
            break
        heading = re.match(r"### .*\((\w+)\)\s*$", line)
        if heading:
            current = sections.setdefault(heading.group(1), set())
        elif current is not None and (item := re.match(r"- `([\w.]+)`", line)):
            current.add(item.group(1))
    return sections


def test_every_option_has_a_line_in_commands_md():
    """Every config option (a field of any command's config dataclass, walked recursively) has its line in
    docs/commands.md, under its config's heading, and no line there names an option that no longer exists."""
    from opa.quickstart import QuickstartConfig

    hints = typing.get_type_hints(QuickstartConfig)
    nested = {hints[f.name] for f in dataclasses.fields(QuickstartConfig) if dataclasses.is_dataclass(hints[f.name])}
    commands = [*sorted(nested, key=lambda c: c.__name__), ImportConfig, QuickstartConfig]
    # Train's config first, so the types it shares with the others (the segmenter's, the clips') are walked in it.
    commands.sort(key=lambda c: c.__name__ != "TrainConfig")
    assert {c.__name__ for c in commands} >= {"TrainConfig", "PretrainSegConfig", "SimConfig", "ImportConfig",
                                              "PseudoLabelConfig", "EvalConfig", "QuickstartConfig"}
    documented = _documented_options((Path(__file__).resolve().parents[1] / "docs" / "commands.md").read_text())
    seen: set[type] = set()
    expected: dict[str, set[str]] = {}
    for cls in commands:
        # Fields a config inherits (RunConfig's seed, precision, ...) are documented once, under the base's heading.
        base = next((b for b in cls.__mro__[1:] if dataclasses.is_dataclass(b)), None)
        inherited = {f.name for f in dataclasses.fields(base)} if base else set()
        for key in _option_keys(cls, set(commands), seen):
            owner = base.__name__ if key in inherited else cls.__name__
            expected.setdefault(owner, set()).add(key)
    missing = {name: sorted(keys - documented.get(name, set())) for name, keys in expected.items()}
    stale = {name: sorted(keys - expected.get(name, set())) for name, keys in documented.items()}
    assert not any(missing.values()), f"options without a line in docs/commands.md's Every option: {missing}"
    assert not any(stale.values()), f"docs/commands.md's Every option names options that do not exist: {stale}"
