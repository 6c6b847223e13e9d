"""Mask and box AP of a pre-trained segmenter on any data set with the simulator's ground truth.

`opa pretrain-seg` scores its segmenter on its own data's test split; this scores a ``segmenter.pt`` on
another set too (the unseen look, another renderer), the same way (COCO AP over all objects, static ones
included; scores down to 0.05):

    python diagnostics/segmenter_ap.py --segmenter QS/runs/pretrain-seg/segmenter.pt \\
        --data QS/data QS/data-unseen [--split test] [--every 2] [--detect-size 112 144 ...]

``--detect-size``: score the same weights detecting at each of these sizes (``segmenter.detect_size``)
instead of the one the segmenter was saved with.

(QS: an `opa quickstart --out` folder.)
"""
from __future__ import annotations

import argparse
from dataclasses import replace

import torch

from opa.training.checkpoint import load_segmenter
from opa.data.coco import ground_truth_coco
from opa.segmenter.ap import evaluate_detector, format_ap
from opa.segmenter.model import Segmenter
from opa.segmenter.pretrain import detect_fn


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--segmenter", required=True, help="a segmenter.pt written by opa pretrain-seg")
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--every", type=int, default=2, help="score every k-th frame")
    ap.add_argument("--detect-size", type=int, nargs="+", help="detect at these sizes (px, longer side)")
    args = ap.parse_args()
    saved = load_segmenter(args.segmenter)
    torch.set_grad_enabled(False)
    sizes = args.detect_size or [saved.cfg.detect_size]
    for root in args.data:
        gt = ground_truth_coco(root, args.split, every=args.every)
        for size in sizes:
            seg = Segmenter(replace(saved.cfg, detect_size=size), saved.model).eval()
            report = evaluate_detector(detect_fn(seg), root, gt, seg.cfg.image_size, progress=False)
            at = f", detecting at {size or seg.cfg.image_size} px"
            print(format_ap(report, f"{args.segmenter} on {root} ({args.split}, {report['images']} frames{at})"))


if __name__ == "__main__":
    main()
