"""Which numeric precision runs fast on this machine.

bfloat16 autocast halves a step's time on a CPU with AMX (bench/train_step.py: joint 5.08 -> 2.51 s)
and more than doubles it on one without bfloat16 units, where PyTorch emulates it (10.0 -> 24 s on
an AVX-512 Xeon). The CPU configs say ``auto`` and the runs resolve it here, once, before saving
their config.yaml.
"""
from __future__ import annotations

import os
import platform
from pathlib import Path

import torch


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
