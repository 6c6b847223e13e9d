"""Prediction error per predicted step, as the paper reports it.

MSE is the mean over C x H x W of the squared error on the [0, 1] scale (the
paper's and OCVP's form, not the per-frame sum of OpenSTL or SlotFormer), per
predicted step, then mean and standard error (std / sqrt(N)) over test clips.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

import torch
from torch.utils.data import DataLoader

from opa.data.clips import ClipConfig, ClipDataset, collate_clips

Predictor = Callable[[torch.Tensor, int], torch.Tensor]  # (B, 3, S, S), K -> (B, K, 3, S, S)


def copy_last(context: torch.Tensor, steps: int) -> torch.Tensor:
    """The copy-last baseline: the input frame, repeated."""
    return context[:, None].expand(-1, steps, -1, -1, -1)


def mse_per_step(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(B, K) mean per-pixel squared error on [0, 1] of (B, K, 3, H, W) frames."""
    return ((pred.float() - truth.float()) ** 2).mean(dim=(2, 3, 4))


def mean_and_stderr(values: torch.Tensor) -> tuple[float, float]:
    """Mean and standard error (sample std / sqrt(N)) of a 1-D tensor."""
    n = values.numel()
    mean = float(values.mean())
    return mean, (float(values.std(unbiased=True)) / math.sqrt(n) if n > 1 else float("nan"))


@torch.no_grad()
def evaluate_mse(predictors: dict[str, Predictor], root: str | Path, split: str = "test",
                 clips: ClipConfig | None = None, batch_size: int = 8) -> dict[str, Any]:
    """MSE per step (mean and standard error over clips) of each predictor on the same clips."""
    clips = clips or ClipConfig()
    ds = ClipDataset(root, split, clips, with_gt=False)
    if len(ds) == 0:
        raise ValueError(f"{root}: no {split} clips for {clips}")
    per: dict[str, list[torch.Tensor]] = {name: [] for name in predictors}
    for batch in DataLoader(ds, batch_size=batch_size, collate_fn=collate_clips):
        frames = batch["frames"]
        context, truth = frames[:, clips.context - 1], frames[:, clips.context:]
        for name, fn in predictors.items():
            per[name].append(mse_per_step(fn(context, truth.shape[1]), truth))
    out: dict[str, Any] = {"split": split, "clips": len(ds), "metric": "MSE, mean per pixel on [0, 1]"}
    for name, chunks in per.items():
        m = torch.cat(chunks)  # (N, K)
        steps = [mean_and_stderr(m[:, k]) for k in range(m.shape[1])]
        mean, se = mean_and_stderr(m.mean(1))
        out[name] = {"per_step": [{"mean": a, "stderr": b} for a, b in steps], "mean": mean, "stderr": se}
    return out


def model_predictor(model) -> Predictor:
    """An OPA model as a predictor: rolled out from the context frame."""
    def predict(context: torch.Tensor, steps: int) -> torch.Tensor:
        model.eval()
        return torch.stack([o["I_hat"] for o in model.rollout(context, steps)], 1)

    return predict


def format_mse(report: dict[str, Any]) -> str:
    names = [k for k, v in report.items() if isinstance(v, dict) and "per_step" in v]
    k = len(report[names[0]]["per_step"])
    head = f"{'model':<12}" + "".join(f"{'step ' + str(i + 1):>20}" for i in range(k)) + f"{'mean':>20}"
    lines = [f"{report['metric']}, {report['split']} split, {report['clips']} clips (mean +- standard error)", head]
    for n in names:
        r = report[n]
        cells = "".join(f"{s['mean']:>11.6f} +-{s['stderr']:.6f}" for s in r["per_step"])
        lines.append(f"{n:<12}{cells}{r['mean']:>11.6f} +-{r['stderr']:.6f}")
    return "\n".join(lines)
