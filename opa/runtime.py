"""How a run runs on this machine: which numeric precision is fast here, and the settings every
Lightning run shares (:class:`RunConfig`).

Which precision:

bfloat16 autocast halves a step's time on a CPU with AMX (bench/train_step.py: joint 5.08 -> 2.51 s)
and more than doubles it on one without bfloat16 units, where PyTorch emulates it (10.0 -> 24 s on
an AVX-512 Xeon). The CPU configs say ``auto`` and the runs resolve it here, once, before saving
their config.yaml.
"""
from __future__ import annotations

import os
import platform
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, TypeVar

import torch

from opa.config import option


def bf16_native(accelerator: str = "auto") -> bool:
    """Whether bfloat16 runs on native units here: the GPU's, or a CPU's AMX or AVX512-BF16.

    Without them PyTorch emulates bfloat16 on the CPU and autocast makes every step slower
    (bench/train_step.py on an AVX-512 Xeon without either: joint 10.0 s fp32 against 24 s bf16).
    """
    if accelerator in ("gpu", "cuda", "auto") and torch.cuda.is_available():
        return torch.cuda.is_bf16_supported()
    return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())


def resolve_precision(precision: str, accelerator: str = "auto") -> str:
    """``auto`` -> ``bf16-mixed`` where :func:`bf16_native`, else ``32-true``; any other value as given."""
    if precision != "auto":
        return precision
    return "bf16-mixed" if bf16_native(accelerator) else "32-true"


def machine() -> dict[str, object]:
    """What a run's timings depend on: the CPU's name and cores, whether it has bfloat16 units, the GPU."""
    cpu = platform.processor() or platform.machine()
    try:  # Linux names the model in /proc/cpuinfo; platform.processor() is often empty there
        cpu = next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "cpu_bf16_units": bf16_native("cpu"),
            "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


@dataclass
class RunConfig:
    """How a Lightning run runs, the same keys in ``opa pretrain-seg`` and ``opa train``.

    A base class rather than a nested section, so the keys stay top-level (``seed: 3``,
    ``accelerator=gpu``, ``--devices 2``) and every saved ``config.yaml`` and checkpoint loads as it was.
    """

    seed: int = option(0, "seeds weights init, data order and random clip starts")
    num_workers: int = option(0, "data-loading processes")
    accelerator: str = option("auto", "cpu, gpu or auto")
    devices: int = option(1, "devices (DDP when more than 1)")
    precision: str = option(
        "32-true", "Lightning precision, e.g. 16-mixed or bf16-mixed; auto: bf16-mixed where this machine has "
        "bfloat16 units (a GPU that has them, a CPU with AMX or AVX512-BF16), else 32-true")


R = TypeVar("R", bound=RunConfig)


def with_machine_precision(cfg: R, log: Callable[[str], None] = print) -> R:
    """``cfg`` with its ``auto`` precisions made concrete for this machine, saying so in one line.

    The runs save the result as their config.yaml, so it records what ran. A TrainConfig's
    stage-1 cache (``staged.cache.bf16: auto``) and segmenter pre-training follow the same rule.
    """
    native = bf16_native(cfg.accelerator)
    machine = "bf16-mixed" if native else "32-true"  # resolve_precision("auto", ...), computed once
    out, resolved = cfg, False
    if cfg.precision == "auto":
        out, resolved = replace(out, precision=machine), True
    staged = getattr(cfg, "staged", None)
    if staged is not None and staged.cache.bf16 == "auto":
        out, resolved = replace(out, staged=replace(staged, cache=replace(staged.cache, bf16=native))), True
    pretrain = getattr(cfg, "pretrain", None)
    if pretrain is not None and pretrain.precision == "auto":
        pretrain = replace(pretrain, precision=resolve_precision("auto", pretrain.accelerator))
        out, resolved = replace(out, pretrain=pretrain), True
    if resolved:
        log(f"precision auto -> {machine}: this machine has {'' if native else 'no '}"
            "bfloat16 units (GPU, or CPU AMX / AVX512-BF16)")
    return out
