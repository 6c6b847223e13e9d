"""How good are L_con's targets? (docs/results.md, "The segmenter held still", 2026-12-18)

On the test clips, OPA's training loss (``OPA.losses``: entities of the input frame, each later frame's
detections associated as ``model.targets`` and ``model.association`` say) is run once; for every entity
matched to a true object at the input frame (box IoU >= 0.5), each step's target centre is compared with
that object's true centre. Printed per step, for the objects that move and those that stay: how many
targets are missing, within 2 px, beyond 5 px, the median error, and the objects' true motion (px). Then, for
the objects that move, how much of their true motion D's boxes (as the loss sees them: no hold_below) and the
targets carry: the least-squares slope
of each displacement from the input box on the true one (1: all of it; 0: none), and the mean distances.

    python diagnostics/target_quality.py --checkpoint QS/runs/opa/checkpoints/last.ckpt --data QS/data \\
        [--targets predicted|tracked|extrapolated]

(QS: an `opa quickstart --out` folder.)
"""
from __future__ import annotations

import argparse
import statistics
from dataclasses import replace

import torch
from torch.utils.data import DataLoader

from opa.model.boxes import cxcywh_to_xyxy
from opa.training.checkpoint import load_checkpoint
from opa.data.clips import ClipConfig, ClipDataset, collate_clips
from opa.evaluation.objects import match_objects, moved_objects


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--targets", choices=("predicted", "tracked", "extrapolated"), default=None,
                    help="model.targets for this run (default: the checkpoint's): the rules compared on one model")
    args = ap.parse_args()
    model = load_checkpoint(args.checkpoint)
    if args.targets:
        model.cfg = replace(model.cfg, targets=args.targets)
    if model.oracle:
        raise SystemExit(f"{args.checkpoint}: an oracle's targets are the ground truth itself")
    clips = ClipConfig()
    size = clips.size
    rows: list[tuple[bool, int, float | None, float]] = []  # moving, step, error (None: no target), true motion
    # moving objects with a target: step, D's displacement, the target's, the true one (px, from the input box)
    shifts: list[tuple[int, torch.Tensor, torch.Tensor, torch.Tensor]] = []
    with torch.no_grad():
        for batch in DataLoader(ClipDataset(args.data, args.split, clips), batch_size=8, collate_fn=collate_clips):
            gt = batch["gt"]
            _, outs = model.losses(batch["frames"])
            centres = (gt["boxes"][..., :2] + gt["boxes"][..., 2:]) / 2
            moved = moved_objects(gt, 0, clips.horizon)
            for b in range(gt["boxes"].shape[0]):
                seen = gt["visible"][b, 0] & gt["valid"][b]
                inp = cxcywh_to_xyxy(outs[0]["boxes_in"][b].float(), size)
                for e, o in match_objects(inp, outs[0]["valid"][b], gt["boxes"][b, 0], seen):
                    moving = bool(moved[b, o])
                    for k, out in enumerate(outs, 1):
                        if not bool(gt["visible"][b, k, o]):  # hidden: its box is a placeholder
                            continue
                        tgt, true = out["target"], centres[b, k, o]
                        motion = float(torch.linalg.vector_norm(true - centres[b, 0, o]))
                        err = (float(torch.linalg.vector_norm(tgt["boxes"][b, e, :2].float() * size - true))
                               if bool(tgt["matched"][b, e]) else None)
                        rows.append((moving, k, err, motion))
                        if moving and err is not None:
                            start = outs[0]["boxes_in"][b, e, :2].float() * size
                            shifts.append((k, out["boxes"][b, e, :2].float() * size - start,
                                           tgt["boxes"][b, e, :2].float() * size - start, true - centres[b, 0, o]))
    print(f"{args.data} ({args.split}), targets {model.cfg.targets}, association {model.cfg.association}:")
    for moving in (True, False):
        for k in range(1, clips.horizon + 1):
            r = [x for x in rows if x[0] == moving and x[1] == k]
            if not r:
                continue
            errs = [x[2] for x in r if x[2] is not None]
            median = f"{statistics.median(errs):.2f}" if errs else "-"
            print(f"  {'moving' if moving else 'static'} objects, step {k}: {len(r)} matched entities, "
                  f"{len(r) - len(errs)} without a target, {sum(x <= 2 for x in errs)} within 2 px, "
                  f"{sum(x > 5 for x in errs)} beyond 5 px, median error {median} px, "
                  f"true motion {statistics.mean(x[3] for x in r):.2f} px")
    for k in range(1, clips.horizon + 1):
        r = [x for x in shifts if x[0] == k]
        if not r:
            continue
        d, t, true = (torch.stack([x[i] for x in r]) for i in (1, 2, 3))
        energy = max(float((true * true).sum()), 1e-9)

        def slope(x: torch.Tensor) -> float:
            return float((x * true).sum()) / energy

        def dist(x: torch.Tensor) -> float:
            return float(torch.linalg.vector_norm(x, dim=-1).mean())
        print(f"  moving objects, step {k}: slope on the true motion: D {slope(d):.2f}, targets {slope(t):.2f}; "
              f"mean motion D {dist(d):.2f} px, targets {dist(t):.2f} px, true {dist(true):.2f} px")


if __name__ == "__main__":
    main()
