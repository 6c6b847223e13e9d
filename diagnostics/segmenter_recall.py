"""How many of the objects that move does a segmenter find? (docs/results.md, "The segmenter held still", 2026-12-18)

For the test clips' input frames (the paper's protocol: frame 4 of 4, 6, 8, 10), the objects whose centre
moves more than 0.5 px by the last predicted frame, and how many of them the top 6 detections scoring at
least each threshold match (box IoU >= 0.5, one to one): what OPA's entities can be at ``model.min_score``;
then, at the first threshold (OPA's 0.9), how many are matched by the objects' box area (small ones are missed).

    python diagnostics/segmenter_recall.py --checkpoint QS/runs/opa/checkpoints/last.ckpt --data QS/data \\
        [--segmenter QS/runs/pretrain-seg/segmenter.pt]

QS is an `opa quickstart --out` folder. The segmenter is the checkpoint's (after its training), or
``--segmenter``'s weights put into it.
"""
from __future__ import annotations

import argparse

import torch
from torch.utils.data import DataLoader
from torchvision.ops import box_area

from opa.training.checkpoint import load_checkpoint, load_segmenter_weights
from opa.data.clips import ClipConfig, ClipDataset, collate_clips
from opa.evaluation.objects import match_objects, moved_objects

THRESHOLDS = (0.9, 0.7, 0.5, 0.3, 0.0)
AREAS = (100.0, 200.0)  # box area bins, px^2 at the clips' size: under 10 x 10 px, under 14 x 14, the rest


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--segmenter")
    ap.add_argument("--split", default="test")
    ap.add_argument("--entities", type=int, default=6)
    args = ap.parse_args()
    model = load_checkpoint(args.checkpoint)
    if args.segmenter:
        load_segmenter_weights(model, args.segmenter)
    clips = ClipConfig()
    ds = ClipDataset(args.data, args.split, clips)
    found = {t: [0, 0] for t in THRESHOLDS}
    moving = total = 0
    by_area = [[0, 0] for _ in range(len(AREAS) + 1)]
    last = clips.horizon
    with torch.no_grad():
        for batch in DataLoader(ds, batch_size=8, collate_fn=collate_clips):
            gt = batch["gt"]
            moved = moved_objects(gt, 0, last)
            for b, d in enumerate(model.segmenter.detect(batch["frames"][:, 0])):
                seen = gt["visible"][b, 0] & gt["valid"][b]
                moves = moved[b]
                moving += int(moves.sum())
                total += int(seen.sum())
                top = torch.zeros(len(d.scores), dtype=torch.bool)
                top[torch.argsort(d.scores, descending=True)[:args.entities]] = True
                for t in THRESHOLDS:
                    pairs = match_objects(d.boxes.float(), top & (d.scores >= t), gt["boxes"][b, 0].float(), seen)
                    found[t][0] += sum(1 for _, o in pairs if bool(moves[o]))
                    found[t][1] += len(pairs)
                    if t == THRESHOLDS[0]:
                        matched = {o for _, o in pairs}
                        area = box_area(gt["boxes"][b, 0].float())
                        for o in torch.nonzero(seen).flatten().tolist():
                            k = sum(float(area[o]) >= a for a in AREAS)
                            by_area[k][0] += o in matched
                            by_area[k][1] += 1
    print(f"{args.data} ({args.split}): {moving} of {total} objects move; the top {args.entities} detections "
          f"scoring at least ... match:")
    for t in THRESHOLDS:
        print(f"  {t:.1f}: {found[t][0]}/{moving} of those that move, {found[t][1]}/{total} of all")
    names = [f"under {AREAS[0]:.0f} px^2"] + [f"{a:.0f}-{b:.0f} px^2" for a, b in zip(AREAS, AREAS[1:])] + \
        [f"{AREAS[-1]:.0f} px^2 and more"]
    print(f"at {THRESHOLDS[0]}, by box area: " + ", ".join(f"{n} {m}/{k}" for n, (m, k) in zip(names, by_area)))


if __name__ == "__main__":
    main()
