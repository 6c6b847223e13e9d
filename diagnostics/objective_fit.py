"""Does OPA's D fit its own training objective? (docs/results.md, "Averaged weights, no joint steps on a
frozen segmenter", 2026-12-18)

Scores two checkpoints' D on L_con's box term (the model's own ``box_loss``) over a split's clips, once
against the targets OPA trains on (the detections of each later frame, associated as ``model.targets`` and
``model.association`` say, from the entities the segmenter finds) and once against the true objects (the
oracle's entities and targets), each beside the same term with every box held where it was found. Both
models get the same segmenter (``--segmenter``), so the entities and targets are the same for both.

    python diagnostics/objective_fit.py --oracle QS/runs/opa-oracle/checkpoints/last.ckpt \\
        --opa QS/runs/opa/checkpoints/last.ckpt --data QS/data --segmenter QS/runs/pretrain-seg/segmenter.pt

(QS: an `opa quickstart --out` folder.)
"""
from __future__ import annotations

import argparse

import torch
from torch.utils.data import DataLoader

from opa.training.checkpoint import load_checkpoint, load_segmenter_weights
from opa.data.clips import ClipConfig, ClipDataset, collate_clips


def box_term(model, batches: list, true_objects: bool, held: bool) -> float:
    """The mean of L_con's box term over the clips, the model fed the true objects or its detections."""
    model.oracle = model.needs_gt = true_objects
    model.dynamics.hold_boxes = held
    total, clips = 0.0, 0
    with torch.no_grad():
        for batch in batches:
            terms, _ = model.losses(batch["frames"], None, batch["gt"])
            total += float(terms["L_con_box"]) * batch["frames"].shape[0]
            clips += batch["frames"].shape[0]
    model.dynamics.hold_boxes = False
    return total / clips


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--oracle", required=True, help="an opa-oracle checkpoint")
    ap.add_argument("--opa", required=True, help="an opa checkpoint")
    ap.add_argument("--data", required=True, help="a dataset folder with ground truth")
    ap.add_argument("--segmenter", required=True, help="segmenter.pt both models find objects with")
    ap.add_argument("--split", default="train")
    args = ap.parse_args()
    batches = list(DataLoader(ClipDataset(args.data, args.split, ClipConfig()), batch_size=8,
                              collate_fn=collate_clips))
    print(f"{args.data} ({args.split}, {sum(b['frames'].shape[0] for b in batches)} clips): L_con's box term")
    for name, path in (("oracle's D", args.oracle), ("OPA's D", args.opa)):
        model = load_checkpoint(path)
        load_segmenter_weights(model, args.segmenter)
        model.eval()
        for true_objects in (False, True):
            d, held = box_term(model, batches, true_objects, False), box_term(model, batches, true_objects, True)
            print(f"  {name:<11} targets {'true objects' if true_objects else 'detected':<12}: {d:.4f}, boxes held "
                  f"{held:.4f}, ratio {d / held:.3f}")


if __name__ == "__main__":
    main()
