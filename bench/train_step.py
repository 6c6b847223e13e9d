"""Clips per second of an OPA training step, and how a step's time splits among its parts.

    python bench/train_step.py [--config configs/cpu.yaml] [--steps 3] [--batch 4]

Random clips at the config's resolution, random-init weights. The split times
the forward pass of each part (segmenter on the input frame with its losses,
segmenter on the future frames, dynamics, generator) with the backward pass
reported as a whole.
"""
from __future__ import annotations

import argparse
import time
from collections import defaultdict

import torch

from opa import config as config_lib
from opa.model import OPA
from opa.training.train import TrainConfig


def _timed(store: dict[str, float], name: str, fn):
    def wrapper(*args, **kwargs):
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        store[name] += time.perf_counter() - t
        return out

    return wrapper


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/cpu.yaml")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    cfg = config_lib.load(TrainConfig, args.config, args.overrides)
    size = cfg.model.segmenter.image_size
    batch = args.batch or cfg.batch_size
    t_len = cfg.clips.length
    torch.manual_seed(0)
    model = OPA(cfg.model)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    frames = torch.rand(batch, t_len, 3, size, size)
    box = torch.tensor([[size * 0.3, size * 0.3, size * 0.5, size * 0.6]])
    mask = torch.zeros(1, size, size, dtype=torch.uint8)
    mask[0, int(size * 0.3):int(size * 0.6), int(size * 0.3):int(size * 0.5)] = 1
    targets = [[{"boxes": box, "masks": mask} for _ in range(batch)] for _ in range(t_len)]

    times: dict[str, float] = defaultdict(float)
    seg = model.segmenter
    seg.detect_and_losses = _timed(times, "segmenter: input frame + L_seg", seg.detect_and_losses)
    seg.detect = _timed(times, "segmenter: future frames (targets)", seg.detect)
    model.dynamics.forward = _timed(times, "dynamics D", model.dynamics.forward)
    model.generator.forward = _timed(times, "generator G", model.generator.forward)

    def step():
        terms, _ = model.losses(frames, targets)
        t = time.perf_counter()
        opt.zero_grad()
        terms["L"].backward()
        opt.step()
        times["backward + update"] += time.perf_counter() - t

    step()  # warm-up
    times.clear()
    start = time.perf_counter()
    for _ in range(args.steps):
        step()
    total = time.perf_counter() - start
    print(f"{args.config}: {size} px, batch {batch}, {t_len - 1} predicted steps, "
          f"{cfg.model.segmenter.backbone} segmenter, {torch.get_num_threads()} threads")
    print(f"{total / args.steps:.2f} s per step, {batch * args.steps / total:.2f} clips/s")
    for name, t in sorted(times.items(), key=lambda kv: -kv[1]):
        print(f"  {name:<38} {t / args.steps:6.2f} s  {100 * t / total:5.1f}%")
    other = total - sum(times.values())
    print(f"  {'rest (association, losses, entities)':<38} {other / args.steps:6.2f} s  {100 * other / total:5.1f}%")


if __name__ == "__main__":
    main()
