"""Mask and box AP of a pre-trained segmenter on any data set with the simulator's ground truth.

`opa pretrain-seg` scores its segmenter on its own data's test split; this scores a ``segmenter.pt`` on
another set too (the unseen look, another renderer), the same way (COCO AP over all objects, static ones
included; scores down to 0.05):

    python diagnostics/segmenter_ap.py --segmenter QS/runs/pretrain-seg/segmenter.pt \\
        --data QS/data QS/data-unseen [--split test] [--every 2]

(QS: an `opa quickstart --out` folder.)
"""
from __future__ import annotations

import argparse

import torch

from opa.training.checkpoint import load_segmenter
from opa.data.coco import ground_truth_coco
from opa.segmenter.ap import evaluate_detector, format_ap
from opa.segmenter.pretrain import detect_fn


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--segmenter", required=True, help="a segmenter.pt written by opa pretrain-seg")
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--every", type=int, default=2, help="score every k-th frame")
    args = ap.parse_args()
    seg = load_segmenter(args.segmenter)
    torch.set_grad_enabled(False)
    for root in args.data:
        gt = ground_truth_coco(root, args.split, every=args.every)
        report = evaluate_detector(detect_fn(seg), root, gt, seg.cfg.image_size, progress=False)
        print(format_ap(report, f"{args.segmenter} on {root} ({args.split}, {report['images']} frames)"))


if __name__ == "__main__":
    main()
