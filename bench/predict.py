"""Time of a K-step rollout against one segmenter forward pass (the CPU config), K = 1, 3, 10.

    python bench/predict.py [--config configs/cpu.yaml] [--checkpoint CKPT] [--repeats 5] [--batch 1]

Without --checkpoint the weights are random (a trained model finds a similar number
of objects, so the timing carries over). Prints the median of --repeats runs, and a step's cost from the K=1 -> K=10 slope.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from opa import config as config_lib
from opa.training.checkpoint import load_checkpoint
from opa.model.opa import OPA
from opa.training.config import TrainConfig


def _median_s(fn, repeats: int) -> float:
    fn()  # warm-up: first calls allocate
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


@torch.no_grad()
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/cpu.yaml")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    if args.checkpoint:
        model = load_checkpoint(args.checkpoint)
    else:
        torch.manual_seed(0)
        model = OPA(config_lib.load(TrainConfig, args.config, args.overrides).model).eval()
    size = model.image_size
    image = torch.rand(args.batch, 3, size, size, generator=torch.Generator().manual_seed(0))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {args.batch}, {size} px, "
          f"{'checkpoint ' + args.checkpoint if args.checkpoint else 'random weights'}")
    seg = _median_s(lambda: model.segmenter.detect(image), args.repeats)
    print(f"segmenter forward (detect):      {seg * 1000:8.1f} ms")
    times = {}
    for k in (1, 3, 10):
        times[k] = _median_s(lambda: model.rollout(image, k), args.repeats)
        print(f"rollout K={k:<2} (detect + K steps): {times[k] * 1000:8.1f} ms  = {times[k] / seg:5.2f} x segmenter")
    # The slope between K=1 and K=10 is the cost of a step (D + G), free of the detect's noise.
    print(f"per predicted step (D + G), from K=1 -> 10: {(times[10] - times[1]) / 9 * 1000:.1f} ms")


if __name__ == "__main__":
    main()
