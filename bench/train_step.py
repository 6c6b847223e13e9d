"""Steps per second of the dynamics stage (D alone) and stage 1 (D and G) on cached segmenter outputs beside
the joint step, one run; or of a pixel baseline's step (method=nofactor, nofactor-gt or simvp).

    python bench/train_step.py [--config configs/cpu.yaml] [--steps 3] [--stage1-steps 20] [--batch 4] [--valid 3] [precision=32-true]
    python bench/train_step.py --config configs/cpu.yaml --steps 20 method=simvp

Random clips at the config's resolution, random-init weights. The joint step is the
paper's (Mask R-CNN forward and backward on the input frame with L_seg, forward on the
future frames, D, G); its time is split among those parts, the backward pass reported
as a whole. The stage-1 step reads the same objects from memory, as the cache serves
them (features in float16), and updates D and G only; the dynamics-stage step reads them
at ``staged.dynamics_batch_size`` clips of ``staged.dynamics_horizon`` steps and updates D only.
A pixel baseline's step is its ``losses`` on a batch of random clips (ground-truth boxes for
nofactor-gt) and an Adam update of all its weights, ``--steps`` of them timed.
"""
from __future__ import annotations

import argparse
import math
import time
from collections import defaultdict

import torch

from opa import config as config_lib
from opa.model.opa import OPA, select_entities
from opa.training.cache import find_objects
from opa.training.train import TrainConfig, build_model, uses_segmenter, with_machine_precision


def _timed(store: dict[str, float], name: str, fn):
    def wrapper(*args, **kwargs):
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        store[name] += time.perf_counter() - t
        return out

    return wrapper


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/cpu.yaml")
    ap.add_argument("--steps", type=int, default=3, help="joint steps timed")
    ap.add_argument("--stage1-steps", type=int, default=20, help="stage-1 steps timed")
    ap.add_argument("--dynamics-steps", type=int, default=20, help="dynamics-stage steps timed")
    ap.add_argument("--batch", type=int, default=None, help="clips per step (default: the config's, for both)")
    ap.add_argument("--valid", type=int, default=None,
                    help="objects per clip frame in the stage-1 and dynamics-stage batches (default: what the "
                         "random-init segmenter finds on noise, often none over model.min_score); D and G work on "
                         "those only, so give the data's (the quickstart's: 4)")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    cfg = with_machine_precision(config_lib.load(TrainConfig, args.config, args.overrides))
    size = cfg.model.segmenter.image_size
    batch = args.batch or cfg.batch_size
    batch1 = args.batch or cfg.staged.batch_size or cfg.batch_size
    t_len = cfg.clips.length
    torch.manual_seed(0)
    if not uses_segmenter(cfg):
        _pixel_baseline(cfg, batch, args.steps)
        return
    model = OPA(cfg.model)
    frames = torch.rand(batch, t_len, 3, size, size)
    box = torch.tensor([[size * 0.3, size * 0.3, size * 0.5, size * 0.6]])
    mask = torch.zeros(1, size, size, dtype=torch.uint8)
    mask[0, int(size * 0.3):int(size * 0.6), int(size * 0.3):int(size * 0.5)] = 1
    targets = [[{"boxes": box, "masks": mask} for _ in range(batch)] for _ in range(t_len)]

    # Stage 1: the objects of every clip frame computed once, as the cache does.
    frames1 = torch.rand(batch1, t_len, 3, size, size)
    objects = _with_objects(find_objects(model, frames1), args.valid, size)

    # As Lightning runs them: a bf16 precision puts the forward passes under bfloat16 autocast.
    def autocast():
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.precision.startswith("bf16"))

    def seconds_per_step(loss, params, steps: int) -> float:
        """Adam steps on ``loss()`` over ``params``, one warm-up first; mean seconds a step (NaN for none: a
        stage not timed is left out of the table)."""
        if steps < 1:
            return float("nan")
        opt_ = torch.optim.Adam(params, lr=1e-4)

        def step():
            with autocast():
                value = loss()
            opt_.zero_grad()
            value.backward()
            opt_.step()

        step()
        start = time.perf_counter()
        for _ in range(steps):
            step()
        return (time.perf_counter() - start) / steps

    stage1 = seconds_per_step(lambda: model.cached_losses(frames1, objects)[0]["L"],
                              [*model.dynamics.parameters(), *model.generator.parameters()], args.stage1_steps)
    # The dynamics stage: D alone on the objects of longer clips, more of them a step.
    batch0 = cfg.staged.dynamics_batch_size
    objects0 = _with_objects(find_objects(model, torch.rand(batch0, cfg.staged.dynamics_horizon + 1, 3, size, size)),
                             args.valid, size)
    dynamics = seconds_per_step(lambda: model.dynamics_losses(objects0)["L"], list(model.dynamics.parameters()),
                                args.dynamics_steps)

    times: dict[str, float] = defaultdict(float)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    seg = model.segmenter
    seg.detect_and_losses = _timed(times, "segmenter: input frame + L_seg", seg.detect_and_losses)
    seg.detect_targets = _timed(times, "segmenter: future frames (targets)", seg.detect_targets)
    model.dynamics.forward = _timed(times, "dynamics D", model.dynamics.forward)
    model.generator.forward = _timed(times, "generator G", model.generator.forward)

    def joint_step():
        with autocast():
            terms, _ = model.losses(frames, targets)
        t = time.perf_counter()
        opt.zero_grad()
        terms["L"].backward()
        opt.step()
        times["backward + update"] += time.perf_counter() - t

    joint_step()  # warm-up
    times.clear()
    start = time.perf_counter()
    for _ in range(args.steps):
        joint_step()
    total = time.perf_counter() - start
    joint = total / args.steps
    print(f"{args.config}: {size} px, {t_len - 1} predicted steps ({cfg.staged.dynamics_horizon} in the dynamics "
          f"stage), {cfg.model.segmenter.backbone} segmenter, D interaction {cfg.model.dynamics.interaction}, "
          f"width {cfg.model.dynamics.width}, reduce {cfg.model.dynamics.reduce}, precision {cfg.precision}, "
          f"{torch.get_num_threads()} threads")
    found = select_entities(objects.detections(0), cfg.model.entities, size, cfg.model.dynamics.patch_size,
                            cfg.model.min_score).valid.sum(1).float().mean()
    print(f"stage 1 and dynamics stage: {found:.1f} of the {cfg.model.entities} entity slots of a clip hold an "
          f"object (--valid)")
    print(f"{'':<14}{'batch':>6}{'s/step':>9}{'steps/s':>9}{'clips/s':>9}")
    for name, b, sec in (("dynamics", batch0, dynamics), ("stage 1", batch1, stage1)):
        if not math.isnan(sec):
            print(f"{name:<14}{b:>6}{sec:>9.3f}{1 / sec:>9.2f}{b / sec:>9.1f}")
    print(f"{'joint':<14}{batch:>6}{joint:>9.3f}{1 / joint:>9.2f}{batch / joint:>9.1f}")
    print(f"stage 1 takes {joint / stage1:.1f} x the joint step's steps/s ({joint * batch1 / (stage1 * batch):.1f} x its clips/s)")
    print("joint step:")
    for name, t in sorted(times.items(), key=lambda kv: -kv[1]):
        print(f"  {name:<38} {t / args.steps:6.2f} s  {100 * t / total:5.1f}%")
    other = total - sum(times.values())
    print(f"  {'rest (association, losses, entities)':<38} {other / args.steps:6.2f} s  {100 * other / total:5.1f}%")


def _with_objects(objects, valid: int | None, size: int):
    """``objects`` with every clip frame holding ``valid`` confident, non-overlapping objects (None: as found)."""
    if valid is None:
        return objects
    b, t, d = objects.boxes.shape[:3]
    if valid > d:
        raise SystemExit(f"--valid {valid}: the cache keeps {d} objects a frame")
    g = torch.Generator().manual_seed(0)
    side = size / (valid + 1)
    x0 = torch.arange(d, dtype=torch.float32) * side + side / 4  # a row of boxes, side / 2 apart
    boxes = torch.stack([x0, torch.full_like(x0, size * 0.4), x0 + side * 0.5, torch.full_like(x0, size * 0.6)], -1)
    objects.boxes = boxes.expand(b, t, d, 4).clone()
    objects.scores = (torch.arange(d) < valid).float().expand(b, t, d).clone()
    objects.masks = torch.rand(objects.masks.shape, generator=g)
    objects.count = torch.full((b, t), valid)
    return objects


def _pixel_baseline(cfg: TrainConfig, batch: int, steps: int) -> None:
    """Seconds per training step of nofactor, nofactor-gt or simvp, as Lightning runs it (autocast, Adam)."""
    size, t_len = cfg.clips.size, cfg.clips.length
    model = build_model(cfg)
    frames = torch.rand(batch, t_len, 3, size, size)
    # Two ground-truth boxes a frame, for nofactor-gt (the others do not read them).
    boxes = torch.tensor([[0.2, 0.2, 0.4, 0.5], [0.5, 0.5, 0.8, 0.7]]) * size
    gt = {"boxes": boxes.expand(batch, t_len, 2, 4).clone(), "visible": torch.ones(batch, t_len, 2, dtype=torch.bool),
          "valid": torch.ones(batch, 2, dtype=torch.bool)}
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    bf16 = cfg.precision.startswith("bf16")

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = model.losses(frames, None, gt, cfg.clips.context)[0]["L"]
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()  # warm-up
    start = time.perf_counter()
    for _ in range(steps):
        step()
    sec = (time.perf_counter() - start) / steps
    params = sum(p.numel() for p in model.parameters())
    print(f"{cfg.method}: {size} px, {cfg.clips.context} context frame(s), {cfg.clips.horizon} predicted, "
          f"{params / 1e6:.2f} M weights, precision {cfg.precision}, {torch.get_num_threads()} threads")
    print(f"batch {batch}: {sec:.3f} s/step, {1 / sec:.2f} steps/s, {batch / sec:.1f} clips/s")


if __name__ == "__main__":
    main()
