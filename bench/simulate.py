"""Frames per second of `opa simulate`, beside the floor of physics + rendering alone.

    python bench/simulate.py [--videos 6] [--size 224] [--workers 1]

The floor steps the same scenes and renders RGB only (no segmentation pass,
ground truth or PNG writing), so the gap between the two numbers is what the
dataset bookkeeping costs.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from opa.data.sim.scene import sample_scene  # noqa: E402
from opa.data.sim.simulate import SimConfig, Simulation, simulate  # noqa: E402


def floor_fps(cfg: SimConfig) -> float:
    frames, start = 0, time.perf_counter()
    for i in range(cfg.videos):
        sim = Simulation(cfg, sample_scene(cfg, i))
        for t in range(cfg.frames):
            if t:
                sim.step_frame()
            sim.render_rgb()
            frames += 1
        sim.close()
    return frames / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", type=int, default=6)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args()
    cfg = SimConfig(videos=args.videos, size=args.size, frames=args.frames, workers=args.workers)
    with tempfile.TemporaryDirectory() as tmp:
        result = simulate(cfg, tmp, log=lambda m: None)
    floor = floor_fps(SimConfig(videos=args.videos, size=args.size, frames=args.frames))
    print(f"size {args.size}px, {args.videos} videos x {args.frames} frames, workers {args.workers}")
    print(f"opa simulate (physics, RGB + segmentation render, ground truth, PNG): {result['fps']:.1f} frames/s")
    print(f"floor (physics + RGB render only, 1 process):                          {floor:.1f} frames/s")
    print(f"ratio: {result['fps'] / floor:.2f}")


if __name__ == "__main__":
    main()
