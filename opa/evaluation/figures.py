"""The evaluation's pictures: the paper's Fig. 3 (qualitative grid), Fig. 6 (the
object-centric composite) and per-step error curves, written beside the metrics.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from opa.evaluation.tables import scored_models
from opa.io import write_image
from opa.viz import caption, grid, label_rows, save_figure, write_gif


def _labelled(rows: list[list[np.ndarray]], row_labels: list[str], col_labels: list[str]) -> np.ndarray:
    """A grid with a label tile before each row and a caption strip above each column."""
    blank = np.full_like(rows[0][0], 255)
    top = grid([[caption(blank, text)[:14] for text in ["", *col_labels]]])
    body = grid(label_rows(rows, row_labels))
    return np.concatenate([top, np.full((2, top.shape[1], 3), 255, np.uint8), body], 0)


def qualitative_grid(draw: dict[str, Any], clip: int) -> np.ndarray:
    """Fig. 3 for one clip: ground truth, then each model, over the input and predicted steps."""
    truth = draw["truth"][clip]
    rows, labels = [list(truth)], ["ground truth"]
    for name, frames in draw["frames"].items():
        rows.append(list(frames[clip]))
        labels.append(name)
    return _labelled(rows, labels, ["input" if t == 0 else f"t+{t}" for t in range(len(truth))])


def parts_grid(parts: dict[str, np.ndarray]) -> np.ndarray:
    """Fig. 6 for one clip: per predicted step, the objects I_obj, the kept background I_back,
    the synthesised pixels I_synth and the predicted frame I_hat."""
    keys = ("I_obj", "I_back", "I_synth", "I_hat")
    rows = [list(parts[k]) for k in keys]
    return _labelled(rows, ["objects\nI_obj", "background\nI_back", "synthesised\nI_synth", "prediction\nI_hat"],
                     [f"t+{k + 1}" for k in range(len(rows[0]))])


def error_curves(report: dict[str, Any], path: Path) -> Path | None:
    """Per-step curves of each frame metric, one panel per metric, error bars = standard error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = scored_models(report)  # a guarded model's curve, and its own frames' beside it
    metrics = [m for m in ("mse", "psnr", "ssim", "lpips") if any(m in v for v in models.values())]
    if not metrics:
        return None
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.6 * len(metrics), 3.0), squeeze=False)
    for ax, m in zip(axes[0], metrics):
        for name, v in models.items():
            if m not in v:
                continue
            steps = np.arange(1, len(v[m]["per_step"]) + 1)
            mean = [s["mean"] for s in v[m]["per_step"]]
            se = [0.0 if np.isnan(s["stderr"]) else s["stderr"] for s in v[m]["per_step"]]
            ax.errorbar(steps, mean, yerr=se, marker="o", capsize=3, label=name)
        ax.set_xlabel("predicted step")
        ax.set_title(m.upper())
        ax.set_xticks(steps)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize="small")
    fig.tight_layout()
    return save_figure(fig, path)


def write_figures(out: str | Path, report: dict[str, Any], draw: dict[str, Any]) -> list[tuple[str, str]]:
    """Fig. 3 grids and GIFs, Fig. 6 grids and the curves into ``out``; (caption, file name) of each."""
    out = Path(out)
    made: list[tuple[str, str]] = []
    if error_curves(report, out / "curves.png") is not None:
        made.append(("error per predicted step (mean ± standard error)", "curves.png"))
    for i in range(len(draw["truth"])):
        name = f"qualitative_{i:02d}.png"
        write_image(out / name, qualitative_grid(draw, i))
        made.append((f"clip {i}: ground truth and each model (Fig. 3)", name))
        # One GIF per clip: truth and models side by side, frame by frame.
        cols = [draw["truth"][i]] + [f[i] for f in draw["frames"].values()]
        labels = ["truth"] + list(draw["frames"])
        seq = [grid([[caption(c[t], lab) for c, lab in zip(cols, labels)]]) for t in range(len(cols[0]))]
        write_gif(out / f"qualitative_{i:02d}.gif", seq, fps=2)
        made.append((f"clip {i} as a GIF", f"qualitative_{i:02d}.gif"))
    for name, clips in draw["parts"].items():
        for i, parts in enumerate(clips):
            fn = f"objects_{name}_{i:02d}.png"
            write_image(out / fn, parts_grid(parts))
            made.append((f"{name}, clip {i}: the composite's parts per step (Fig. 6)", fn))
    return made
