"""Frame metrics of video prediction as the paper reports them (Table I), and their summaries.

Per predicted step k and per clip, then mean and standard error (std / sqrt(N))
over the test clips (one clip per video in the paper's protocol):

- MSE: mean over C x H x W of the squared error on the [0, 1] scale (the paper's
  and OCVP's form, not the per-frame sum of OpenSTL or SlotFormer).
- PSNR (dB, data range 1, capped at 100 dB where a frame is reproduced exactly)
  and SSIM (Gaussian window 11, sigma 1.5), both torchmetrics.
- LPIPS: the ``lpips`` package, AlexNet, inputs in [0, 1] with ``normalize=True``
  (the authors passed [0, 1] without it, so their numbers are on another scale).
  Computed only when the AlexNet ImageNet weights are on this machine; else it
  is reported as unavailable, with the file that would enable it.

A model's MSE is also given as a ratio to copy-last's on the same clips
(``ratio_summary``), with its standard error paired by clip.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

import torch

PSNR_CAP = 100.0
LPIPS_ALEXNET = "alexnet-owt-7be5be79.pth"
FRAME_METRICS = ("mse", "psnr", "ssim", "lpips")


def copy_last(context: torch.Tensor, steps: int) -> torch.Tensor:
    """(B, K, 3, S, S): the input frame repeated K times."""
    return context[:, None].expand(-1, steps, -1, -1, -1)


def mse_per_step(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(B, K) mean per-pixel squared error on [0, 1] of (B, K, 3, H, W) frames."""
    return ((pred.float() - truth.float()) ** 2).mean(dim=(2, 3, 4))


def psnr_per_step(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(B, K) PSNR in dB (data range 1), capped at ``PSNR_CAP`` for an exact reproduction."""
    from torchmetrics.functional.image import peak_signal_noise_ratio

    b, k = pred.shape[:2]
    p = peak_signal_noise_ratio(pred.flatten(0, 1).float(), truth.flatten(0, 1).float(), data_range=1.0,
                                reduction="none", dim=(1, 2, 3))
    return p.clamp(max=PSNR_CAP).nan_to_num(PSNR_CAP).view(b, k)


def ssim_per_step(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(B, K) SSIM (torchmetrics' defaults: Gaussian window 11, sigma 1.5, data range 1)."""
    from torchmetrics.functional.image import structural_similarity_index_measure

    b, k = pred.shape[:2]
    s = structural_similarity_index_measure(pred.flatten(0, 1).float(), truth.flatten(0, 1).float(),
                                            data_range=1.0, reduction="none")
    return s.view(b, k)


def mean_and_stderr(values: torch.Tensor) -> tuple[float, float]:
    """Mean and standard error (sample std / sqrt(N)) of a 1-D tensor."""
    n = values.numel()
    mean = float(values.mean())
    return mean, (float(values.std(unbiased=True)) / math.sqrt(n) if n > 1 else float("nan"))


# ---- LPIPS --------------------------------------------------------------------------------

def lpips_weights_path() -> Path:
    """Where torchvision (and so ``lpips``) looks for the AlexNet ImageNet weights: the torch hub cache."""
    return Path(torch.hub.get_dir()) / "checkpoints" / LPIPS_ALEXNET


def load_lpips() -> tuple[Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None, str]:
    """LPIPS (AlexNet, ``normalize=True``) as ``fn(pred, truth) -> (N,)``, or None and the reason.

    Never downloads and never stands in another network: without the AlexNet file in
    the torch hub cache the metric is unavailable, and the message says where to put it.
    """
    path = lpips_weights_path()
    if not path.is_file():
        return None, (f"LPIPS unavailable: AlexNet weights {LPIPS_ALEXNET} not found at {path} "
                      f"(copy them there, or set TORCH_HOME to a folder whose hub/checkpoints holds them)")
    try:
        import lpips
    except ModuleNotFoundError:
        return None, "LPIPS unavailable: the lpips package is not installed (pip install lpips)"
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # lpips still passes torchvision's deprecated `pretrained=`
        net = lpips.LPIPS(net="alex", verbose=False).eval()

    @torch.no_grad()
    def fn(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
        return net(pred.float(), truth.float(), normalize=True).flatten()

    return fn, f"LPIPS: lpips AlexNet, normalize=True, backbone from {path}"


# ---- summaries over clips -----------------------------------------------------------------

def step_summary(values: torch.Tensor) -> dict[str, Any]:
    """(N, K) per-clip values -> per step and mean-over-steps, each mean and standard error."""
    per_step = [mean_and_stderr(values[:, k]) for k in range(values.shape[1])]
    mean, se = mean_and_stderr(values.mean(1))
    return {"per_step": [{"mean": a, "stderr": b} for a, b in per_step], "mean": mean, "stderr": se}


def ratio_summary(model: torch.Tensor, base: torch.Tensor) -> dict[str, Any]:
    """A model's MSE over a baseline's on the same clips, (N, K) each: per step and over the steps, the
    ratio of the means R = mean(m) / mean(c) with its standard error paired by clip (the ratio estimator's
    delta method: std(m_i - R c_i) / (sqrt(N) mean(c))), so whether a model is below copy-last is read
    against the spread of the clips both were scored on, not of each alone."""
    def one(m: torch.Tensor, c: torch.Tensor) -> dict[str, float | None]:
        cm = float(c.mean())
        if cm <= 0:
            return {"ratio": None, "stderr": None}
        r = float(m.mean()) / cm
        se = float((m - r * c).std(unbiased=True)) / (math.sqrt(m.numel()) * cm) if m.numel() > 1 else float("nan")
        return {"ratio": r, "stderr": se}

    model, base = model.double(), base.double()
    return {"per_step": [one(model[:, k], base[:, k]) for k in range(model.shape[1])],
            **one(model.mean(1), base.mean(1))}


def list_summary(values: list[float]) -> dict[str, Any]:
    """Mean, standard error and count of a list of values; None where it is empty."""
    if not values:
        return {"mean": None, "stderr": None, "n": 0}
    m, se = mean_and_stderr(torch.tensor(values, dtype=torch.float64))
    return {"mean": m, "stderr": se, "n": len(values)}
