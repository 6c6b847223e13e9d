"""Self-training labels: what a trained segmenter finds that motion never showed (``--rounds K``).

The paper trains Mask R-CNN once, on masks of moving objects, and relies on
it to generalise to static ones. Self-training (as in MOD-UV, ECCV 2024)
goes further: after a round, the segmenter runs on the training frames, and
its confident detections that no motion mask covers join the motion masks as
the next round's labels. The motion masks stay as they are: they are the only
labels that come from outside the model.

The next round's COCO file keeps only the frames that were self-labelled (every
``every``-th, at most ``limit`` of them evenly spaced over the videos) so that no
frame teaches the segmenter that an object it would have found, but was not
asked about, is background. Its ``info``
records the rule: round, score threshold, overlap rule and counts; each
annotation carries ``source``: ``motion`` or ``self``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from tqdm import tqdm

from opa.data.coco import load_image
from opa.data.store import decode_mask
from opa.segmenter.ap import detections_to_coco
from opa.io import atomic_write_json, read_json
from opa.segmenter.config import SelfTrainConfig

Detector = Callable[[torch.Tensor], Any]


def evenly_spaced(items: list[Any], limit: int | None) -> list[Any]:
    """At most ``limit`` of ``items``, evenly spaced from the first (all of them when ``limit`` is None or
    not below their number): over a list sorted by video, a few frames of every video, not all of a few."""
    if limit is None or len(items) <= limit:
        return items
    return [items[int(k * len(items) / limit)] for k in range(limit)]


def covered_share(mask: np.ndarray, motion: list[np.ndarray]) -> float:
    """The largest share of ``mask``'s pixels that one motion mask covers (0 without motion masks)."""
    area = mask.sum()
    if area == 0 or not motion:
        return 0.0
    return max(float((mask & m).sum()) / area for m in motion)


def self_labels(root: str | Path, base: dict[str, Any], detect: Detector, size: int, cfg: SelfTrainConfig,
                round_: int, batch_size: int = 16, limit: int | None = None,
                videos: list[str] | None = None) -> dict[str, Any]:
    """The next round's COCO labels: ``base``'s motion masks plus confident detections no motion mask covers.

    ``detect`` maps a batch of frames (B, 3, size, size) to detections (the
    segmenter in eval mode); ``base`` is the motion labels' COCO dict
    (``labels/pseudo_train.json``). ``limit``: at most that many frames, evenly
    spaced over the videos (every ``every``-th frame first); ``videos``: only
    those videos' frames (``train_videos``: the next round reads no others).
    """
    root = Path(root)
    wanted = None if videos is None else set(videos)
    images = [im for im in base["images"] if wanted is None or im.get("video") in wanted]
    images = sorted(images, key=lambda im: (im.get("video", ""), im.get("frame", 0), im["id"]))
    keep = evenly_spaced([im for im in images if im.get("frame", 0) % cfg.every == 0], limit)
    motion: dict[int, list[dict[str, Any]]] = {im["id"]: [] for im in keep}
    for a in base["annotations"]:
        if a["image_id"] in motion:
            motion[a["image_id"]].append(a)
    anns: list[dict[str, Any]] = []
    added = 0
    for s in tqdm(range(0, len(keep), batch_size), desc=f"self-label (round {round_ + 1})", unit="batch",
                  disable=None):
        chunk = keep[s:s + batch_size]
        with torch.no_grad():
            dets = detect(torch.stack([load_image(root, im["file_name"], size) for im in chunk]))
        results = detections_to_coco(dets, [im["id"] for im in chunk], size, chunk[0]["height"], chunk[0]["width"])
        by_image: dict[int, list[dict[str, Any]]] = {}
        for r in results:
            if r["score"] >= cfg.score:
                by_image.setdefault(r["image_id"], []).append(r)
        for im in chunk:
            own = motion[im["id"]]
            for a in own:
                anns.append({**a, "id": len(anns) + 1, "source": "motion"})
            masks = [decode_mask(a["segmentation"]) for a in own]
            for r in by_image.get(im["id"], []):
                m = decode_mask(r["segmentation"])
                if m.sum() == 0 or covered_share(m, masks) > cfg.overlap:
                    continue
                x, y, w, h = r["bbox"]
                anns.append({"id": len(anns) + 1, "image_id": im["id"], "category_id": 1,
                             "segmentation": r["segmentation"], "area": int(m.sum()), "bbox": [x, y, w, h],
                             "iscrowd": 0, "score": r["score"], "source": "self"})
                masks.append(m)  # two detections of one object: the second is covered by the first
                added += 1
    info = dict(base.get("info", {}))
    info["self_training"] = {"round": round_ + 1, "from_round": round_, "score": cfg.score, "overlap": cfg.overlap,
                             "overlap_rule": "a detection joins when no motion mask covers more than `overlap` of "
                                             "its pixels", "every": cfg.every, "images": len(keep),
                             "motion_annotations": len(anns) - added, "added": added}
    return {"info": info, "images": keep, "annotations": anns, "categories": base["categories"]}


def write_self_labels(path: Path, root: Path, base_path: Path, detect: Detector, size: int, cfg: SelfTrainConfig,
                      round_: int, log: Callable[[str], None] = print, limit: int | None = None,
                      videos: list[str] | None = None) -> dict[str, Any]:
    """:func:`self_labels` written atomically to ``path``; an existing complete file is reused (resume)."""
    if path.is_file():
        try:
            return read_json(path)["info"]["self_training"]
        except (ValueError, KeyError):
            pass  # a file from elsewhere: made again
    coco = self_labels(root, read_json(base_path), detect, size, cfg, round_, limit=limit, videos=videos)
    atomic_write_json(path, coco, indent=None)
    info = coco["info"]["self_training"]
    log(f"{path}: round {round_ + 1} labels, {info['motion_annotations']} motion masks + {info['added']} "
        f"self-labelled on {info['images']} frames (score >= {cfg.score}, covered <= {cfg.overlap})")
    return info
