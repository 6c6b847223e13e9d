"""``opa inspect``: what a dataset folder holds, at a glance or as JSON."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from tqdm import tqdm

from opa.data.store import SPLITS, Store, decode_mask
from opa.io import write_image
from opa.viz import grid, overlay, write_gif, write_index


def summarize(root: str | Path) -> dict[str, Any]:
    """Videos and frames per split, frame size, annotations present, objects per video."""
    st = Store(root)
    per_split = {}
    for split in SPLITS:
        recs = st.videos(split)
        objects = [r.num_objects for r in recs if r.num_objects is not None]
        per_split[split] = {
            "videos": len(recs),
            "frames": sum(r.num_frames for r in recs),
            "with_ground_truth": sum(r.has_gt for r in recs),
            "objects_per_video": (
                {"min": min(objects), "mean": round(sum(objects) / len(objects), 2), "max": max(objects)}
                if objects else None
            ),
        }
    labels = st.labels_dir()
    pseudo = [f"pseudo_{s}.json" for s in SPLITS if (labels / f"pseudo_{s}.json").is_file()]
    frame_sizes = sorted({(r.height, r.width) for r in st.records})
    return {
        "root": str(st.root),
        "source": st.manifest.get("source"),
        "sources": st.manifest.get("sources", []),
        "producer": st.manifest.get("producer"),
        "videos": len(st.records),
        "frames": sum(r.num_frames for r in st.records),
        "frame_size": [list(s) for s in frame_sizes],
        "frames_per_video": sorted({r.num_frames for r in st.records}),
        "ground_truth": any(r.has_gt for r in st.records),
        "pseudo_labels": pseudo,
        "splits": per_split,
    }


def format_summary(s: dict[str, Any]) -> str:
    sizes = ", ".join(f"{w}x{h}" for h, w in s["frame_size"]) or "-"
    fpv = s["frames_per_video"]
    lines = [
        f"dataset      {s['root']}  (source: {', '.join(s['sources']) or s['source']})",
        f"videos       {s['videos']}  frames {s['frames']}  frame size {sizes}  "
        f"frames/video {fpv[0] if len(fpv) == 1 else (f'{fpv[0]}-{fpv[-1]}' if fpv else '-')}",
        f"annotations  ground truth: {'yes' if s['ground_truth'] else 'no'}; "
        f"pseudo labels: {', '.join(s['pseudo_labels']) or 'none'}",
        "",
        f"{'split':<6} {'videos':>7} {'frames':>8} {'with GT':>8} {'objects/video (min/mean/max)':>30}",
    ]
    for split, v in s["splits"].items():
        o = v["objects_per_video"]
        objs = f"{o['min']}/{o['mean']}/{o['max']}" if o else "-"
        lines.append(f"{split:<6} {v['videos']:>7} {v['frames']:>8} {v['with_ground_truth']:>8} {objs:>30}")
    return "\n".join(lines)


def render_videos(root: str | Path, count: int, out: str | Path | None = None, log=print) -> Path:
    """Look at the data: for ``count`` videos, a GIF and a contact sheet with ground-truth masks.

    Each GIF frame shows the frame beside the same frame with its ground-truth
    masks tinted and boxes drawn (frame only where there is no ground truth).
    Writes ``index.html`` listing them; returns the folder.
    """
    st = Store(root)
    out = Path(out) if out is not None else st.root / "viz"
    recs = st.videos()[:count]
    items = []
    for rec in tqdm(recs, desc="viz", unit="video", disable=None):
        gt = st.ground_truth(rec.name)
        scale = max(1, 224 // max(rec.height, rec.width))
        panels = []
        for t in range(rec.num_frames):
            frame = st.read_frame(rec.name, t)
            big = overlay(frame, scale=scale)
            if gt is None:
                panels.append(big)
                continue
            objs = gt["frames"][t]
            masks = [decode_mask(o["mask"]) if o.get("mask") else None for o in objs]
            panels.append(grid([[big, overlay(frame, masks, [o["box"] for o in objs], scale=scale)]]))
        fps = st.meta(rec.name).get("fps") or 8.0
        write_gif(out / f"{rec.name}.gif", panels, fps=fps)
        step = max(1, rec.num_frames // 8)
        write_image(out / f"{rec.name}.png", grid([[p] for p in panels[::step]]))
        items.append((f"{rec.name} ({rec.split}, {rec.num_frames} frames)", f"{rec.name}.gif"))
    write_index(out / "index.html", f"opa inspect: {st.root}", items)
    log(f"{out}: {len(items)} video(s) drawn; open {out / 'index.html'}")
    return out
