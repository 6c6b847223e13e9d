"""Milliseconds per segmenter call: a training step, detect(), and detect() with backward.

    python bench/segmenter.py [--backbones resnet18,resnet50] [--sizes 112,128] [--batch 4] [--steps 5]
    python bench/segmenter.py --data DATA [--config configs/pretrain-seg-cpu.yaml] [--steps 30] [key=value ...]
    python bench/segmenter.py --run SEG

With ``--run`` it reads a finished pre-training (``opa pretrain-seg``'s or the quickstart's
``runs/pretrain-seg`` folder) and prints, per round, its steps per second of training and the mask
AP50 it reached per minute of training, at each point of its AP curve and at its end: the figure a
change to the segmenter or its schedule is judged by (compare runs of one machine kind).

With ``--data`` it profiles ``opa pretrain-seg``'s step on DATA's pseudo labels
instead, as pretrain-seg builds it (config file and overrides): seconds per
step split into data loading (the DataLoader's next batch), forward (L_seg),
backward and the optimiser step, then the AP evaluation pretrain-seg runs
before and after training (the eval split's every ``eval_every``-th frame):
detection, and COCO's scoring.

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

from opa.segmenter.model import SegmenterConfig, build_segmenter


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


def profile_pretrain(data: str, config: str | None, overrides: list[str], steps: int) -> None:
    from torch.utils.data import DataLoader

    from opa import config as config_lib
    from opa.data.coco import CocoInstances, collate_instances, ground_truth_coco
    from opa.segmenter import ap as segmentation
    from opa.segmenter.pretrain import PretrainSegConfig, SegmenterModule, detect_fn, label_file, with_machine_precision

    cfg = with_machine_precision(config_lib.load(PretrainSegConfig, config, config_lib.parse_overrides(overrides)))
    torch.manual_seed(cfg.seed)
    size = cfg.segmenter.image_size
    t0 = time.perf_counter()
    train = CocoInstances(data, label_file(data, "train"), size, skip_empty=cfg.skip_empty)
    index_s = time.perf_counter() - t0
    loader = DataLoader(train, batch_size=cfg.batch_size, shuffle=True, collate_fn=collate_instances,
                        num_workers=cfg.num_workers, drop_last=True)
    module = SegmenterModule(cfg)
    opt = module.configure_optimizers()["optimizer"]
    seg = module.segmenter
    seg.train()
    parts = {"data": 0.0, "forward": 0.0, "backward": 0.0, "optimiser": 0.0}
    it = iter(loader)
    for step in range(steps + 1):  # step 0 is a warm-up, not counted
        t = [time.perf_counter()]
        try:
            images, targets = next(it)
        except StopIteration:
            it = iter(loader)
            images, targets = next(it)
        t.append(time.perf_counter())
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.precision.startswith("bf16")):
            loss = seg.losses(images, targets)["L_seg"]
        t.append(time.perf_counter())
        opt.zero_grad()
        loss.backward()
        t.append(time.perf_counter())
        opt.step()
        t.append(time.perf_counter())
        if step:
            for k, a, b in zip(parts, t[:-1], t[1:]):
                parts[k] += b - a
    total = sum(parts.values())
    print(f"{data}: {len(train)} training frames (index {index_s:.1f} s), batch {cfg.batch_size}, "
          f"{cfg.segmenter.backbone} at {size} px, {cfg.num_workers} workers, {torch.get_num_threads()} threads, "
          f"precision {cfg.precision}, roi_sampling {cfg.segmenter.roi_sampling}")
    print(f"pretrain step, mean of {steps}: {total / steps:.3f} s = " + ", ".join(
        f"{k} {v / steps:.3f} s ({100 * v / total:.0f}%)" for k, v in parts.items()))

    gt = ground_truth_coco(data, cfg.eval_split, every=cfg.eval_every)
    timing = {"detect": 0.0, "score": 0.0}
    real_coco_ap = segmentation.coco_ap

    def timed_ap(*a, **kw):
        t1 = time.perf_counter()
        try:
            return real_coco_ap(*a, **kw)
        finally:
            timing["score"] += time.perf_counter() - t1

    segmentation.coco_ap = timed_ap
    seg.eval()
    t1 = time.perf_counter()
    segmentation.evaluate_detector(detect_fn(seg, cfg.precision), data, gt, size, progress=False)
    timing["detect"] = time.perf_counter() - t1 - timing["score"]
    segmentation.coco_ap = real_coco_ap
    print(f"AP evaluation ({cfg.eval_split}, {len(gt['images'])} frames, {len(gt['annotations'])} objects, "
          f"this model after {steps} steps): detection {timing['detect']:.1f} s, COCO scoring {timing['score']:.1f} s; "
          f"pretrain-seg runs it twice (before and after training)")


def summarise_run(seg: str, figure: str | None = None) -> None:
    """Steps per second and mask AP50 per training minute of a finished pre-training, round by round."""
    import json
    import os
    from pathlib import Path

    from opa.runtime import machine

    root = Path(seg)
    # Several rounds train in SEG/round<r> (each with its round.json); one trains in SEG itself.
    rounds = [(f.parent, json.loads(f.read_text())) for f in sorted(root.glob("round*/round.json"))]
    if not rounds and (root / "eval.json").is_file():
        rounds = [(root, json.loads((root / "eval.json").read_text())["rounds"][0])]
    elif not rounds and (root / "ap_curve.json").is_file():  # stopped before its end: the curve so far
        rounds = [(root, {"round": 1})]
        print(f"{root}: unfinished (no eval.json); its AP curve so far")
    elif not rounds:
        raise SystemExit(f"{root}: neither eval.json nor ap_curve.json: not a pre-training folder")
    here = machine()
    print(f"{root}: {here['cpu']}, {here['cores']} cores, bfloat16 units: {here['cpu_bf16_units']} "
          f"({os.environ.get('OMP_NUM_THREADS', torch.get_num_threads())} threads now)")
    # Minutes count from the first round's first step: a later round's AP50 was bought by every round before it.
    print(f"{'round':>5} {'step':>6} {'train min':>9} {'steps/s':>8} {'mask AP50':>9} {'AP50/min':>9}   "
          f"(minutes and AP50 per minute over all rounds so far)")
    before = 0.0
    for folder, entry in rounds:
        if entry.get("skipped"):
            print(f"{entry['round']:>5} skipped: {entry['skipped']}")
            continue
        curve = folder / "ap_curve.json"
        points = json.loads(curve.read_text())["points"] if curve.is_file() else []
        for p in points:  # AP on the curve's frames, at training seconds (AP scoring not counted)
            minutes = (before + p["seconds"]) / 60
            other = f"; curve_data {p['other']:.3f}" if "other" in p else ""
            print(f"{entry.get('round', 1):>5} {p['step']:>6} {minutes:>9.2f} {p['step'] / p['seconds']:>8.2f} "
                  f"{p['all']:>9.3f} {p['all'] / minutes:>9.3f}   (AP curve, {len(points)} points{other})")
        if points and figure:
            _curve_figure(points, figure, f"{root} (round {entry.get('round', 1)})")
        ap50, seconds = entry.get("mask_AP50"), entry.get("train_seconds")
        if ap50 is not None and seconds:
            minutes = (before + seconds) / 60
            print(f"{entry.get('round', 1):>5} {entry['steps']:>6} {minutes:>9.2f} {entry['steps'] / seconds:>8.2f} "
                  f"{ap50:>9.3f} {ap50 / minutes:>9.3f}   (end of round, eval split)")
        elif ap50 is not None:
            print(f"{entry.get('round', 1):>5} {entry.get('steps', '?'):>6} {'':>9} {'':>8} {ap50:>9.3f} "
                  f"{'':>9}   (end of round; its training time was not recorded)")
        before += seconds or 0.0
        if entry.get("cut_short"):
            c = entry["cut_short"]
            print(f"{'':>5} its {c['minutes']:g} min safety bound stopped it at step {c['step']} of {c['of']}")


def _curve_figure(points: list[dict], path: str, title: str) -> None:
    """Mask AP50 against steps: the eval split, and curve_data's set where the curve scored one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 3.2))
    steps = [p["step"] for p in points]
    ax.plot(steps, [p["all"] for p in points], marker="o", label="own look (test split)")
    for part, style in (("static", ":"), ("moving", "--")):
        if all(p.get(part) is not None for p in points):
            ax.plot(steps, [p[part] for p in points], style, color="C0", alpha=0.7, label=f"own look, {part} objects")
    if all("other" in p for p in points):
        ax.plot(steps, [p["other"] for p in points], marker="s", label="curve_data (unseen look)")
    ax.set_xlabel("pre-training step (batch 4)")
    ax.set_ylabel("mask AP50")
    ax.set_title(title, fontsize="small")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small", loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"{path}: the AP curve")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="profile opa pretrain-seg on this dataset's pseudo labels")
    ap.add_argument("--run", default=None, help="summarise a finished pre-training folder: steps/s, AP50 per minute")
    ap.add_argument("--figure", default=None, help="with --run: draw its AP curve into this PNG")
    ap.add_argument("--config", default="configs/pretrain-seg-cpu.yaml", help="with --data: the pretrain-seg config")
    ap.add_argument("overrides", nargs="*", metavar="key=value", help="with --data: config overrides")
    ap.add_argument("--backbones", default="resnet18,resnet50")
    ap.add_argument("--sizes", default="112,128")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--proposals-detect", type=int, default=SegmenterConfig.proposals_detect)
    args = ap.parse_args()
    if args.run:
        summarise_run(args.run, args.figure)
        return
    if args.data:
        profile_pretrain(args.data, args.config, args.overrides, max(args.steps, 1))
        return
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
