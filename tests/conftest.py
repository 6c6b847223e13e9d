"""Shared fixtures: one tiny simulated dataset, made once per test session."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from opa.data.sim.simulate import SimConfig, simulate  # noqa: E402

TINY = dict(videos=5, frames=10, size=64, min_height=2, max_height=4, seed=3, splits="0.6,0.2,0.2")
NATIVE_BF16 = ("bfloat16 is emulated on this CPU (about 10 x slower), where precision: auto never chooses it; "
               "it runs where the CPU has the units")


def pytest_configure(config) -> None:
    config.addinivalue_line("markers", f"native_bf16: a bf16 test, skipped where {NATIVE_BF16}")


def pytest_runtest_setup(item) -> None:
    from opa.runtime import bf16_native

    if item.get_closest_marker("native_bf16") and not bf16_native("cpu"):
        pytest.skip(NATIVE_BF16)


@pytest.fixture(scope="session")
def tiny_sim(tmp_path_factory) -> Path:
    """Five falling stacks, 10 frames of 64 px, with ground truth."""
    out = tmp_path_factory.mktemp("tiny_sim")
    simulate(SimConfig(**TINY), out, log=lambda msg: None)
    return out


@pytest.fixture(scope="session")
def tiny_labels(tiny_sim) -> Path:
    """The tiny dataset with its pseudo labels (labels/pseudo_<split>.json)."""
    from opa.motion.pseudo_labels import PseudoLabelConfig, label_dataset

    label_dataset(tiny_sim, PseudoLabelConfig(size=64), log=lambda msg: None)
    return tiny_sim
