"""Does D move the objects far enough? OPA scored with each predicted step's box motion scaled by s.

docs/results.md, "Where OPA's gap lies now" (2026-12-24), has the answer this gave: s > 1 is better on the test
split, so D moves too little; the 8 val clips do not agree on how much more.

    python diagnostics/motion_scale.py --checkpoint QS/runs/opa/checkpoints/last.ckpt --data QS/data \\
        [--split val] [--scales 1 1.5 2 2.5]

One ``opa evaluate`` table (copy-last and one row per s). At each step the centre motion D predicts from the
state before is multiplied by s before G draws it and the next step starts from it; s = 1 is the model as trained.
Not an option of the model: a scale chosen on a val split was tried (``model.fit_motion``, 2026-12-18) and removed.
"""
from __future__ import annotations

import argparse
from dataclasses import replace

import torch

from opa import config as config_lib
from opa.evaluation.loop import CopyLast, EvalConfig, evaluate
from opa.evaluation.tables import format_table
from opa.model.entities import Entities
from opa.training.checkpoint import load_checkpoint


def scaled(checkpoint: str, s: float):
    """The checkpoint's model with D's step (``OPA.advance``) moving every centre s times as far."""
    model = load_checkpoint(checkpoint)
    advance = model.advance

    def further(state: Entities) -> Entities:
        nxt = advance(state)
        centres = state.boxes[..., :2] + s * (nxt.boxes[..., :2] - state.boxes[..., :2])
        return replace(nxt, boxes=torch.cat([centres, nxt.boxes[..., 2:]], -1),
                       velocity=centres - state.boxes[..., :2])

    model.advance = further  # the instance's D step; the class's is untouched
    return model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, help="an opa checkpoint")
    ap.add_argument("--data", required=True, help="a dataset folder")
    ap.add_argument("--split", default="test")
    ap.add_argument("--scales", type=float, nargs="+", default=[1.0, 1.5, 2.0, 2.5])
    args = ap.parse_args()
    cfg = config_lib.load(EvalConfig, None, {"split": args.split, "lpips": False, "samples": 0})
    models = {"copy-last": CopyLast(), **{f"opa-x{s:g}": scaled(args.checkpoint, s) for s in args.scales}}
    report, _ = evaluate(models, args.data, cfg)
    print(format_table(report))


if __name__ == "__main__":
    main()
