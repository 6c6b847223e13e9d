"""Frame pairs per second of each optical flow backend, and the share of pseudo-labelling time spent in flow.

    python bench/pseudo_label.py [--data DIR] [--videos 4] [--raft-random] [--raft-pairs 3]

Without ``--data`` a few videos are simulated (224 px, 32 frames) into a
temporary folder. Flow is timed on consecutive frame pairs resized to 112 px
(the model resolution the labels use) and 224 px. RAFT runs only when its
weights are found (``flow.raft_weights`` or torchvision's cache); with
``--raft-random`` it runs with randomly initialised weights, for timing only
(its flow is meaningless). Then ``label_dataset`` labels the videos with the
default settings (into a temporary folder; ``--data`` is left untouched) and
the time it spends in flow, in the rest of the rule (components, hulls, RLE,
files) and in the comparison with ground truth is printed.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

# Before any MuJoCo rendering: loading triton (torchvision's models import it) into a process that already
# holds a MuJoCo EGL context segfaults.
import torch  # noqa: E402
from torchvision.models.optical_flow import raft_small  # noqa: E402

from opa.data import store  # noqa: E402
from opa.data.clips import resize_frame  # noqa: E402
from opa.motion.flow import FlowConfig, flow_fn, raft_weights_path  # noqa: E402
from opa.motion.pseudo_labels import PseudoLabelConfig, label_dataset  # noqa: E402
from opa.motion.quality import format_quality  # noqa: E402


def load_pairs(root: Path, limit: int | None = None) -> list[tuple]:
    st = store.Store(root)
    frames = []
    for rec in st.videos():
        video = [st.read_frame(rec.name, t) for t in range(rec.num_frames)]
        frames.extend(zip(video[:-1], video[1:]))
    return frames[:limit] if limit else frames


def pairs_per_second(flow, pairs: list[tuple], size: int) -> float:
    resized = [(resize_frame(a, size), resize_frame(b, size)) for a, b in pairs]
    flow(*resized[0])  # warm-up: first-call allocations and caches
    start = time.perf_counter()
    for a, b in resized:
        flow(a, b)
    return len(resized) / (time.perf_counter() - start)


def shadow_dataset(data: Path, tmp: Path) -> Path:
    """A dataset folder whose videos are ``data``'s (linked), so labels go to ``tmp``, not into ``data``."""
    tmp.mkdir(parents=True)
    (tmp / "videos").symlink_to((data / "videos").resolve(), target_is_directory=True)
    (tmp / "manifest.json").write_bytes((data / "manifest.json").read_bytes())
    return tmp


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="dataset folder to time on (default: simulate one)")
    ap.add_argument("--videos", type=int, default=4, help="videos to simulate when --data is not given")
    ap.add_argument("--raft-random", action="store_true", help="time RAFT with random weights when none are found")
    ap.add_argument("--raft-pairs", type=int, default=3, help="frame pairs to time RAFT on (it is slow on a CPU)")
    args = ap.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.data is None:
            from opa.data.sim.simulate import SimConfig, simulate

            data = tmp / "sim"
            simulate(SimConfig(videos=args.videos, seed=1, workers=min(2, args.videos)), data, log=lambda m: None)
        else:
            data = args.data
        pairs = load_pairs(data)
        rec = store.Store(data).videos()[0]
        print(f"data: {data if args.data else 'simulated'} ({len(pairs)} frame pairs, stored {rec.width}x{rec.height}), "
              f"{torch.get_num_threads()} CPU threads")

        backends: list[tuple[str, FlowConfig | None, str]] = [
            ("dis (fine preset, default)", FlowConfig(backend="dis"), ""),
            ("dis (OpenCV medium preset)", FlowConfig(backend="dis", dis_preset="medium"), ""),
            ("farneback", FlowConfig(backend="farneback"), ""),
        ]
        try:
            raft_weights_path(FlowConfig(backend="raft"))
            backends.append(("raft small", FlowConfig(backend="raft"), ""))
        except FileNotFoundError as err:
            if args.raft_random:
                path = tmp / "raft_small_random.pth"
                torch.save(raft_small(weights=None).state_dict(), path)
                backends.append(("raft small, RANDOM weights (timing only)",
                                 FlowConfig(backend="raft", raft_weights=str(path)), ""))
            else:
                backends.append(("raft small", None, f"skipped: {err} (--raft-random times it with random weights)"))

        print(f"\n{'backend':<42} {'112 px':>12} {'224 px':>12}")
        for name, cfg, note in backends:
            if cfg is None:
                print(f"{name:<42} {note}")
                continue
            subset = pairs[:args.raft_pairs] if cfg.backend == "raft" else pairs
            flow = flow_fn(cfg)
            rates = [pairs_per_second(flow, subset, size) for size in (112, 224)]
            extra = f"   ({len(subset)} pairs)" if cfg.backend == "raft" else ""
            print(f"{name:<42} {rates[0]:>8.1f} p/s {rates[1]:>8.1f} p/s{extra}")

        root = shadow_dataset(data, tmp / "label")
        cfg = PseudoLabelConfig()
        out = label_dataset(root, cfg, log=lambda m: None)
        total, flow_s, qual_s = out["seconds"], out["flow_seconds"], out["quality_seconds"]
        print(f"\nlabel_dataset (defaults: dis {cfg.flow.dis_preset}, {cfg.size} px): {out['pairs']} pairs in {total:.2f} s "
              f"= {out['pairs'] / total:.1f} pairs/s")
        print(f"  flow              {flow_s:6.2f} s  {flow_s / total:6.1%}")
        print(f"  rule, RLE, files  {total - flow_s - qual_s:6.2f} s  {(total - flow_s - qual_s) / total:6.1%}  "
              f"(frame reading and resizing included)")
        print(f"  quality vs GT     {qual_s:6.2f} s  {qual_s / total:6.1%}")
        if any(q is not None for q in out["quality"].values()):
            print()
            print(format_quality(out["quality"]))


if __name__ == "__main__":
    main()
