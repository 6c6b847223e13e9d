"""Milliseconds per segmenter call: a training step, detect(), and detect() with backward.

    python bench/segmenter.py [--backbones resnet18,resnet50] [--sizes 112,128] [--batch 4] [--steps 5]

Random initialisation (no weights are needed), synthetic frames with three coloured
squares each and their boxes and masks. "train step" is losses() + backward + an SGD
step; "detect" is detect() in eval mode under no_grad (inference, pseudo-label
checks); "detect+bwd" is detect() in train mode with a backward from f_seg and
m_seg, as OPA's joint training uses it. One warm-up call, then the mean of --steps.
The figures depend on the machine's load; compare rows from one run.
"""
from __future__ import annotations

import argparse
import time
from typing import Callable

import torch

from opa.segmenter import SegmenterConfig, build_segmenter


def scene(batch: int, size: int, seed: int = 0) -> tuple[torch.Tensor, list[dict[str, torch.Tensor]]]:
    g = torch.Generator().manual_seed(seed)
    images = torch.full((batch, 3, size, size), 0.5)
    targets = []
    for i in range(batch):
        boxes, masks = [], torch.zeros(3, size, size, dtype=torch.uint8)
        for j in range(3):
            side = int(torch.randint(size // 10, size // 4, (1,), generator=g))
            x0, y0 = (int(v) for v in torch.randint(0, size - side, (2,), generator=g))
            images[i, :, y0:y0 + side, x0:x0 + side] = torch.rand(3, 1, 1, generator=g)
            masks[j, y0:y0 + side, x0:x0 + side] = 1
            boxes.append([x0, y0, x0 + side, y0 + side])
        targets.append({"boxes": torch.tensor(boxes, dtype=torch.float32), "masks": masks})
    return images, targets


def ms_per_call(fn: Callable[[], None], steps: int) -> float:
    fn()  # warm-up: oneDNN picks its kernels for these shapes
    start = time.perf_counter()
    for _ in range(steps):
        fn()
    return (time.perf_counter() - start) / steps * 1000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backbones", default="resnet18,resnet50")
    ap.add_argument("--sizes", default="112,128")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--proposals-detect", type=int, default=SegmenterConfig.proposals_detect)
    args = ap.parse_args()
    print(f"batch {args.batch}, {args.steps} timed calls after 1 warm-up, random init, "
          f"{torch.get_num_threads()} threads, proposals_detect {args.proposals_detect}")
    print(f"{'backbone':<10} {'size':>5} {'train step':>11} {'detect':>9} {'detect+bwd':>11}   (ms per call)")
    for backbone in args.backbones.split(","):
        for size in (int(s) for s in args.sizes.split(",")):
            torch.manual_seed(0)
            cfg = SegmenterConfig(backbone=backbone, init="none", image_size=size,
                                  proposals_detect=args.proposals_detect)
            seg = build_segmenter(cfg)
            images, targets = scene(args.batch, size)
            opt = torch.optim.SGD([p for p in seg.parameters() if p.requires_grad], lr=1e-4)

            def train_step() -> None:
                seg.train()
                opt.zero_grad()
                seg.losses(images, targets)["L_seg"].backward()
                opt.step()

            def detect() -> None:
                seg.eval()
                with torch.no_grad():
                    seg.detect(images)

            def detect_backward() -> None:
                seg.train()
                seg.zero_grad()
                dets = seg.detect(images)
                torch.stack([d.features.mean() + d.masks.mean() for d in dets]).sum().backward()

            row = [ms_per_call(f, args.steps) for f in (train_step, detect, detect_backward)]
            print(f"{backbone:<10} {size:>5} {row[0]:>11.0f} {row[1]:>9.0f} {row[2]:>11.0f}", flush=True)


if __name__ == "__main__":
    main()
