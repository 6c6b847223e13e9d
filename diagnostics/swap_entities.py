"""Which half of OPA falls short: D, or the objects it is given?

docs/results.md, "The segmenter held still" (2026-12-18), has the answer this gave.

Scores up to five models in one ``opa evaluate`` table: an oracle's D (trained on true objects) on the true
objects and on the segmenter's detections, and OPA's D (trained on detections) on its detections and on
the true objects. The checkpoints are used as trained; only where their entities come from is swapped.
A fifth row, ``opa-G/true-motion``, is OPA's G given the true objects and, in place of D's, their true
boxes at every step: what a perfect D would buy OPA (its distance from the ceiling ``gt-shift-inpaint``
is what G's warp and masks cost).

    python diagnostics/swap_entities.py [--oracle QS/runs/opa-oracle/checkpoints/last.ckpt] \\
        --opa QS/runs/opa/checkpoints/last.ckpt --data QS/data --out QS/swap-data \\
        [--segmenter QS/runs/pretrain-seg/segmenter.pt]

QS is an `opa quickstart --out` folder. ``--segmenter`` puts those weights into both detection-fed models
(the oracle's segmenter trained on L_seg beside it; OPA's may have too).
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import torch

from opa import config as config_lib
from opa.model.entities import Entities, gt_slots
from opa.training.checkpoint import load_checkpoint, load_segmenter_weights
from opa.evaluation.loop import CopyLast, EvalConfig, evaluate
from opa.evaluation.tables import finite_or_none, format_table
from opa.io import atomic_write_json, atomic_write_text


class TrueMotion:
    """OPA's checkpoint fed the true objects, its D replaced by their true boxes at each step."""

    needs_gt = True
    needs_masks = True
    method = "opa-G/true-motion"

    def __init__(self, checkpoint: str):
        self.model = _fed(checkpoint, True, None)

    def eval(self) -> "TrueMotion":
        self.model.eval()
        return self

    def to(self, *args, **kwargs) -> "TrueMotion":
        self.model.to(*args, **kwargs)
        return self

    def rollout(self, image: torch.Tensor, steps: int, gt: dict[str, torch.Tensor] | None = None, **_) -> list:
        m = self.model
        start = m.source.observe(image, None, gt)
        step = 0

        def true_boxes(state: Entities) -> Entities:
            nonlocal step
            step += 1
            boxes, _, visible, _ = gt_slots(gt, step, m.cfg.entities, m.image_size, start.order)
            boxes = torch.where((visible & state.valid)[..., None], boxes.to(state.boxes), state.boxes)
            return replace(state, boxes=boxes, velocity=boxes[..., :2] - state.boxes[..., :2])

        m.advance = true_boxes  # the instance's D step; the class's is untouched
        try:
            return m.unroll(image, start.state, steps, hold=m.cfg.hold_below)
        finally:
            del m.advance


def _fed(checkpoint: str, true_objects: bool, segmenter: str | None):
    model = load_checkpoint(checkpoint)
    model.oracle = model.needs_gt = true_objects
    if segmenter and not true_objects:
        load_segmenter_weights(model, segmenter)
    return model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--oracle", help="an opa-oracle checkpoint (left out: OPA's three rows only)")
    ap.add_argument("--opa", required=True, help="an opa checkpoint")
    ap.add_argument("--data", required=True, help="a dataset folder with ground truth")
    ap.add_argument("--out", required=True, help="folder for metrics.json and metrics.md")
    ap.add_argument("--segmenter", help="segmenter.pt for the detection-fed models")
    ap.add_argument("--split", default="test")
    args = ap.parse_args()
    cfg = config_lib.load(EvalConfig, None, {"split": args.split, "lpips": False, "samples": 0})
    models = {"copy-last": CopyLast()}
    if args.oracle:
        models["oracle-D/true"] = _fed(args.oracle, True, args.segmenter)
        models["oracle-D/detected"] = _fed(args.oracle, False, args.segmenter)
    models["opa-D/detected"] = _fed(args.opa, False, args.segmenter)
    models["opa-D/true"] = _fed(args.opa, True, args.segmenter)
    models["opa-G/true-motion"] = TrueMotion(args.opa)
    report, _ = evaluate(models, args.data, cfg)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "metrics.json", finite_or_none(report))
    table = format_table(report)
    atomic_write_text(out / "metrics.md", table + "\n")
    print(table)


if __name__ == "__main__":
    main()
