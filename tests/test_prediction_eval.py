"""Prediction MSE: the paper's per-pixel form, per step, with standard error over clips."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from opa.data.clips import ClipConfig, ClipDataset
from opa.evaluation.prediction import copy_last, evaluate_mse, mean_and_stderr, mse_per_step


def test_mse_is_mean_per_pixel_on_unit_scale():
    truth = torch.zeros(1, 2, 3, 4, 4)
    pred = truth.clone()
    pred[0, 0, :, 0, 0] = 1.0  # one pixel fully wrong in step 1
    assert mse_per_step(pred, truth).tolist() == [[3 / (3 * 16), 0.0]]


def test_standard_error_is_std_over_sqrt_n():
    m, se = mean_and_stderr(torch.tensor([1.0, 2.0, 3.0, 4.0]))
    assert m == 2.5 and se == pytest.approx(np.std([1, 2, 3, 4], ddof=1) / 2)


def test_copy_last_equals_direct_computation(tiny_sim):
    clips = ClipConfig(start=1, stride=2, context=1, horizon=3, size=32)
    report = evaluate_mse({"copy-last": copy_last}, tiny_sim, "train", clips, batch_size=2)
    ds = ClipDataset(tiny_sim, "train", clips)
    direct = []
    for i in range(len(ds)):
        f = ds[i]["frames"].numpy()
        direct.append([np.mean((f[0] - f[k]) ** 2) for k in (1, 2, 3)])
    direct = np.array(direct)
    got = report["copy-last"]
    assert [s["mean"] for s in got["per_step"]] == pytest.approx(direct.mean(0).tolist(), rel=1e-5)
    assert got["mean"] == pytest.approx(direct.mean(), rel=1e-5)
    assert got["stderr"] == pytest.approx(direct.mean(1).std(ddof=1) / math.sqrt(len(direct)), rel=1e-4)
    # Falling stacks: later steps drift further from the input frame.
    assert got["per_step"][2]["mean"] > got["per_step"][0]["mean"] > 0
