"""Which half of OPA falls short: D, or the objects it is given?

docs/results.md, "The segmenter held still" (2026-12-18), has the answer this gave.

Scores four models in one ``opa evaluate`` table: an oracle's D (trained on true objects) on the true
objects and on the segmenter's detections, and OPA's D (trained on detections) on its detections and on
the true objects. The checkpoints are used as trained; only where their entities come from is swapped.

    python diagnostics/swap_entities.py --oracle QS/runs/opa-oracle/checkpoints/last.ckpt \\
        --opa QS/runs/opa/checkpoints/last.ckpt --data QS/data --out QS/swap-data \\
        [--segmenter QS/runs/pretrain-seg/segmenter.pt]

QS is an `opa quickstart --out` folder. ``--segmenter`` puts those weights into both detection-fed models
(the oracle's segmenter trained on L_seg beside it; OPA's may have too).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from opa import config as config_lib
from opa.training.checkpoint import load_checkpoint, load_segmenter_weights
from opa.evaluation.loop import CopyLast, EvalConfig, evaluate
from opa.evaluation.tables import finite_or_none, format_table
from opa.io import atomic_write_json, atomic_write_text


def _fed(checkpoint: str, true_objects: bool, segmenter: str | None):
    model = load_checkpoint(checkpoint)
    model.oracle = model.needs_gt = true_objects
    if segmenter and not true_objects:
        load_segmenter_weights(model, segmenter)
    return model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--oracle", required=True, help="an opa-oracle checkpoint")
    ap.add_argument("--opa", required=True, help="an opa checkpoint")
    ap.add_argument("--data", required=True, help="a dataset folder with ground truth")
    ap.add_argument("--out", required=True, help="folder for metrics.json and metrics.md")
    ap.add_argument("--segmenter", help="segmenter.pt for the detection-fed models")
    ap.add_argument("--split", default="test")
    args = ap.parse_args()
    cfg = config_lib.load(EvalConfig, None, {"split": args.split, "lpips": False, "samples": 0})
    models = {"copy-last": CopyLast(),
              "oracle-D/true": _fed(args.oracle, True, args.segmenter),
              "oracle-D/detected": _fed(args.oracle, False, args.segmenter),
              "opa-D/detected": _fed(args.opa, False, args.segmenter),
              "opa-D/true": _fed(args.opa, True, args.segmenter)}
    report, _ = evaluate(models, args.data, cfg)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "metrics.json", finite_or_none(report))
    table = format_table(report)
    atomic_write_text(out / "metrics.md", table + "\n")
    print(table)


if __name__ == "__main__":
    main()
