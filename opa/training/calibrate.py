"""``model.min_score_keep``: OPA's entity threshold set from the segmenter's own scores on the val videos.

OPA's entities are the detections scoring at least ``model.min_score`` (beyond the paper: where the
segmenter is unsure, the frame is copied). How confident a segmenter is depends on how it was trained:
pre-trained in the same 7.5 minutes, the 80-video quickstart's segmenter found 79% of its val split's
motion masks at 0.9, the 200-video one's 56% at 0.9 and 76% at 0.8, so at 0.9 its OPA left most falling
blocks where they were (docs/results.md, "How sure the segmenter is", 2026-12-21). The rule needs no annotation: the val
split's pseudo labels (what the flow saw move) and the segmenter's detections of them.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from opa.training.checkpoint import load_segmenter
from opa.segmenter.ap import motion_recall
from opa.io import read_json
from opa.segmenter.pretrain import detect_fn

STEP = 0.05  # min_score is lowered in steps of this
FLOOR = 0.5  # and never below this


def candidates(start: float) -> list[float]:
    """The scores tried, from ``start`` down in steps of STEP to FLOOR (``start`` alone when at or below it)."""
    out = [round(start, 4)]
    while out[-1] - STEP >= FLOOR - 1e-9:
        out.append(round(out[-1] - STEP, 4))
    return out


def choose_min_score(recall: dict[str, float | None], start: float, keep: float) -> float:
    """The highest of :func:`candidates` (``start`` down) at which the detections find at least ``keep`` of the
    motion masks that those scoring FLOOR or more find (``recall``: score -> share found, from
    :func:`opa.segmenter.ap.motion_recall` over the same candidates)."""
    tried = candidates(start)
    base = recall.get(f"{tried[-1]:g}")
    if base is None:
        return start
    for s in tried:
        if (recall.get(f"{s:g}") or 0.0) >= keep * base - 1e-9:
            return s
    return tried[-1]


def calibrate_min_score(root: str | Path, segmenter: str | Path, start: float, keep: float,
                        log=print) -> tuple[float, dict[str, Any] | None]:
    """``model.min_score`` for ``segmenter`` on ``root``: ``start`` lowered by :func:`choose_min_score` on the val
    split's pseudo labels (labels/pseudo_val.json); ``start`` itself, said in one line, where there are none.
    Returns the score and what it was chosen on (frames, masks, share found per candidate)."""
    labels = Path(root) / "labels" / "pseudo_val.json"
    coco = read_json(labels) if labels.is_file() else None
    if coco is None or not coco.get("annotations"):
        log(f"{labels}: no motion masks in the val split, so model.min_score stays {start}")
        return start, None
    seg = load_segmenter(segmenter)
    scores = tuple(candidates(start))
    # Its operating thresholds (thresholds=None): the detections OPA's entities come from.
    report = motion_recall(detect_fn(seg, thresholds=None), root, coco, seg.cfg.image_size, scores=scores,
                           progress=False)
    chosen = choose_min_score(report["recall"], start, keep)
    found = ", ".join(f"{r:.2f} at {s}" for s, r in report["recall"].items() if r is not None)
    log(f"model.min_score {chosen} (from {start}): the segmenter finds {found} of the val split's "
        f"{report['masks']} motion masks; the highest that keeps {keep:g} of those found at {scores[-1]:g}")
    return chosen, {**report, "from": start, "keep": keep, "chosen": chosen}


def with_min_score(cfg: Any, score: float) -> Any:
    """``cfg`` (a TrainConfig) with ``model.min_score`` set to ``score``."""
    return replace(cfg, model=replace(cfg.model, min_score=score))
