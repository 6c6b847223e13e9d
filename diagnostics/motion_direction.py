"""Which way does D move an object, and how far, against where it goes? (docs/results.md,
"Targets sought where objects head", 2026-12-22)

Issue 16 asks that the oracle's boxes (true objects in, D trained on them) be at most 0.6 x holding still's
squared centre error at every step; at step 1 they are 0.9-1.2 x. This takes a one-frame model's rollout on
the test clips of the paper's protocol (input frame 4, stride 2) and, for every matched object whose centre
has moved more than MIN_MOTION px by a step, compares D's displacement p (predicted centre minus input box
centre) with the true one d (true centre then minus at the input frame):

- |d| and |p| (rms, px): how far objects go and how far D moves them (|d| is also holding the box still's error);
- cos(p, d) (mean over objects): whether D knows which way (1: the true direction; 0: at right angles, or
  not moved);
- the error |p - d| split into along d and across it (rms, px);
- the same split by whether the object was already moving at the input frame (its centre moved more than
  MIN_MOTION px over the two frames before it, frames 2 -> 4): a fall in progress, whose speed one frame does not
  show, against one that has yet to start.

    python diagnostics/motion_direction.py --checkpoint QS/runs/opa-oracle/checkpoints/last.ckpt \\
        --data QS/data [QS/data-unseen]

(QS: an `opa quickstart --out` folder.)
"""
from __future__ import annotations

import argparse
import math

import torch
from torch.utils.data import DataLoader

from opa.model.boxes import cxcywh_to_xyxy, xyxy_to_cxcywh
from opa.training.checkpoint import load_run
from opa.data.clips import ClipConfig, ClipDataset, collate_clips, gt_since
from opa.evaluation.objects import MIN_MOTION, match_objects


@torch.no_grad()
def collect(model, data: str, split: str, horizon: int) -> list[list[dict[str, float]]]:
    """Per step, one record per matched moving object: d, p (px, model resolution) and whether it was moving."""
    size = model.image_size
    # One frame before the protocol's input (frame 2) comes along only to say what was already moving; the
    # model sees frame 4 alone, as in opa evaluate.
    clips = ClipConfig(start=2, stride=2, context=2, horizon=horizon, size=size)
    ds = ClipDataset(data, split, clips, with_gt=True)
    if len(ds) == 0:
        raise SystemExit(f"{data}: no {split} clips with frames 2, 4, ...")
    out: list[list[dict[str, float]]] = [[] for _ in range(horizon)]
    for batch in DataLoader(ds, batch_size=8, collate_fn=collate_clips):
        frames, gt = batch["frames"], batch["gt"]
        if gt is None:
            raise SystemExit(f"{data}: no ground truth to compare with")
        outs = model.rollout(frames[:, 1], horizon, gt_since(gt, 1))
        c = xyxy_to_cxcywh(gt["boxes"].float(), 1)[..., :2]  # (B, T, O, 2) centres, px
        for b in range(frames.shape[0]):
            vis0 = gt["visible"][b, 1] & gt["valid"][b]
            inp = cxcywh_to_xyxy(outs[0]["boxes_in"][b].float(), size)
            for e, o in match_objects(inp, outs[0]["valid"][b], gt["boxes"][b, 1], vis0):
                was_moving = bool(gt["visible"][b, 0, o]) and float((c[b, 1, o] - c[b, 0, o]).norm()) > MIN_MOTION
                start = outs[0]["boxes_in"][b, e, :2].float() * size
                for k, step in enumerate(outs):
                    t = 2 + k
                    if not bool(gt["visible"][b, t, o]):
                        continue
                    d = c[b, t, o] - c[b, 1, o]
                    if float(d.norm()) <= MIN_MOTION:
                        continue
                    p = step["boxes"][b, e, :2].float() * size - start
                    out[k].append({"dx": float(d[0]), "dy": float(d[1]), "px": float(p[0]), "py": float(p[1]),
                                   "was_moving": float(was_moving)})
    return out


def summary(records: list[dict[str, float]]) -> str:
    if not records:
        return "no moving objects"
    d = torch.tensor([[r["dx"], r["dy"]] for r in records])
    p = torch.tensor([[r["px"], r["py"]] for r in records])
    rms = lambda x: math.sqrt(float((x ** 2).mean()))  # noqa: E731
    dn = d.norm(dim=1)
    u = d / dn[:, None]
    along = ((p - d) * u).sum(1)
    across = (p - d)[:, 0] * -u[:, 1] + (p - d)[:, 1] * u[:, 0]
    pn = p.norm(dim=1)
    cos = torch.where(pn > 1e-6, (p * d).sum(1) / (pn * dn).clamp(min=1e-6), torch.zeros_like(pn))
    return (f"n {len(records):3d}  |d| {rms(dn):5.2f}  |p| {rms(pn):5.2f}  cos {float(cos.mean()):+.2f}  "
            f"|p-d| {rms((p - d).norm(dim=1)):5.2f} (along {rms(along):5.2f}, across {rms(across):5.2f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, help="a one-frame model's checkpoint (OPA or its oracle)")
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--horizon", type=int, default=3)
    args = ap.parse_args()
    model, trained = load_run(args.checkpoint)
    if trained.clips.context != 1:
        raise SystemExit(f"{args.checkpoint}: learnt from {trained.clips.context} context frames; this reads one-frame models")
    model.eval()
    for data in args.data:
        per_step = collect(model, data, args.split, args.horizon)
        print(f"{data} ({args.split}), {args.checkpoint}:")
        for k, records in enumerate(per_step):
            print(f"  step {k + 1} all      {summary(records)}")
            for flag, name in ((1.0, "moving  "), (0.0, "starting")):
                print(f"         {name} {summary([r for r in records if r['was_moving'] == flag])}")


if __name__ == "__main__":
    main()
