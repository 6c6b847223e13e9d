"""COCO box and mask AP of the segmenter against the simulator's ground truth.

The paper's claim is that a Mask R-CNN trained on pseudo labels of *moving*
objects also finds the *static* ones. So AP is reported over all objects, and
over static and moving objects separately (the other group's objects are
marked crowd, which COCO evaluation ignores: a detection of them is neither
a hit nor a false positive).
"""
from __future__ import annotations

import contextlib
import copy
import io
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torchvision.models.detection.roi_heads import paste_masks_in_image

from opa.data.coco import load_image, quiet_coco
from opa.data.store import encode_mask

Detector = Callable[[torch.Tensor], list]  # images (B,3,S,S) -> per image: boxes, scores, masks (N,28,28)


def binary_masks(det, boxes: torch.Tensor, height: int, width: int) -> np.ndarray:
    """A detection's 28 x 28 mask probabilities pasted at ``boxes`` into (N, H, W) bool masks (> 0.5)."""
    if boxes.numel() == 0:
        return np.zeros((0, height, width), bool)
    pasted = paste_masks_in_image(det.masks.detach().float().cpu()[:, None], boxes, (height, width), padding=1)
    return pasted[:, 0].numpy() >= 0.5


def detections_to_coco(dets, image_ids: list[int], size: int, height: int, width: int) -> list[dict[str, Any]]:
    """Detections at model resolution as COCO results on the stored frames (boxes scaled, masks pasted)."""
    out = []
    sx, sy = width / size, height / size
    for det, image_id in zip(dets, image_ids):
        boxes = det.boxes.detach().float().cpu()
        if boxes.numel() == 0:
            continue
        scale = torch.tensor([sx, sy, sx, sy])
        full = boxes * scale
        masks = binary_masks(det, full, height, width)
        for box, score, m in zip(full.tolist(), det.scores.detach().cpu().tolist(), masks):
            x0, y0, x1, y1 = box
            out.append({
                "image_id": int(image_id), "category_id": 1, "score": float(score),
                "bbox": [x0, y0, x1 - x0, y1 - y0], "segmentation": encode_mask(m),
            })
    return out


def _coco_stats(gt: dict[str, Any], results: list[dict[str, Any]], kind: str) -> dict[str, float]:
    from pycocotools.cocoeval import COCOeval

    if not gt["annotations"] or not any(a["iscrowd"] == 0 for a in gt["annotations"]):
        return {"AP": float("nan"), "AP50": float("nan"), "AP75": float("nan"), "AR100": float("nan")}
    coco_gt = quiet_coco(gt)
    with contextlib.redirect_stdout(io.StringIO()):
        coco_dt = coco_gt.loadRes(copy.deepcopy(results)) if results else None
        if coco_dt is None:
            return {"AP": 0.0, "AP50": 0.0, "AP75": 0.0, "AR100": 0.0}
        ev = COCOeval(coco_gt, coco_dt, kind)
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    s = ev.stats
    return {"AP": float(s[0]), "AP50": float(s[1]), "AP75": float(s[2]), "AR100": float(s[8])}


def _subset(gt: dict[str, Any], keep: Callable[[dict[str, Any]], bool]) -> dict[str, Any]:
    anns = [dict(a, iscrowd=0 if keep(a) else 1) for a in gt["annotations"]]
    return dict(gt, annotations=anns)


def coco_ap(gt: dict[str, Any], results: list[dict[str, Any]]) -> dict[str, Any]:
    """Box and mask AP/AP50 over all, static and moving ground-truth objects."""
    groups = {
        "all": lambda a: True,
        "static": lambda a: not a.get("moving", False),
        "moving": lambda a: a.get("moving", False),
    }
    out: dict[str, Any] = {}
    for name, keep in groups.items():
        sub = _subset(gt, keep)
        out[name] = {
            "objects": sum(a["iscrowd"] == 0 for a in sub["annotations"]),
            "box": _coco_stats(sub, results, "bbox"),
            "mask": _coco_stats(sub, results, "segm"),
        }
    out["images"] = len(gt["images"])
    return out


@torch.no_grad()
def evaluate_detector(detect: Detector, root: str | Path, gt: dict[str, Any], size: int,
                      batch_size: int = 8, progress: bool = True) -> dict[str, Any]:
    """Run ``detect`` on the ground-truth images at model resolution and score it with COCO AP."""
    from tqdm import tqdm

    results = []
    starts = range(0, len(gt["images"]), batch_size)
    for s in tqdm(starts, desc="evaluate", unit="batch", disable=None if progress else True):
        chunk = gt["images"][s:s + batch_size]
        images = torch.stack([load_image(root, im["file_name"], size) for im in chunk])
        dets = detect(images)
        # One frame size per dataset: the stored size of the first image.
        results += detections_to_coco(dets, [im["id"] for im in chunk], size, chunk[0]["height"], chunk[0]["width"])
    return {**coco_ap(gt, results), "detections": len(results)}


MOTION_RECALL_SCORES = (0.5, 0.7, 0.8, 0.9, 0.95)


@torch.no_grad()
def motion_recall(detect: Detector, root: str | Path, labels: dict[str, Any], size: int,
                  scores: tuple[float, ...] = MOTION_RECALL_SCORES, batch_size: int = 8,
                  progress: bool = True) -> dict[str, Any]:
    """The share of ``labels``' masks (pseudo labels: what the optical flow saw move, no annotation read) that a
    detection scoring at least s overlaps with mask IoU >= 0.5, for each s in ``scores``; over the frames that
    have a mask. It needs no ground truth, so it is there for any videos. It sorts segmenters by what OPA gets
    from them where mask AP against the ground truth does not: OPA's entities are the detections above
    ``model.min_score``, and a segmenter that finds the moving objects only below it leaves them unmoved
    (docs/results.md, "How sure the segmenter is", 2026-12-21)."""
    from pycocotools import mask as mask_utils
    from tqdm import tqdm

    by_image: dict[int, list[Any]] = {}
    for a in labels["annotations"]:
        if not a.get("iscrowd", 0):
            by_image.setdefault(a["image_id"], []).append(a["segmentation"])
    images = [im for im in labels["images"] if im["id"] in by_image]
    found = np.zeros(len(scores), int)
    total = 0
    starts = range(0, len(images), batch_size)
    for s in tqdm(starts, desc="motion recall", unit="batch", disable=None if progress else True):
        chunk = images[s:s + batch_size]
        dets = detect(torch.stack([load_image(root, im["file_name"], size) for im in chunk]))
        results = detections_to_coco(dets, [im["id"] for im in chunk], size, chunk[0]["height"], chunk[0]["width"])
        for im in chunk:
            masks = by_image[im["id"]]
            total += len(masks)
            mine = [r for r in results if r["image_id"] == im["id"]]
            if not mine:
                continue
            hit = mask_utils.iou([r["segmentation"] for r in mine], masks, [0] * len(masks)) >= 0.5  # (dets, masks)
            score = np.array([r["score"] for r in mine])
            for k, t in enumerate(scores):
                found[k] += int(hit[score >= t].any(axis=0).sum())
    return {"frames": len(images), "masks": total,
            "recall": {f"{t:g}": (float(found[k] / total) if total else None) for k, t in enumerate(scores)}}


def format_motion_recall(report: dict[str, Any]) -> str:
    """One line: the share of the motion masks found at each score."""
    shares = ", ".join(f"{r:.2f} at >= {t}" for t, r in report["recall"].items() if r is not None)
    return f"{report['masks']} motion masks on {report['frames']} frames found: {shares or 'none to find'}"


def format_ap(report: dict[str, Any], title: str = "") -> str:
    lines = [title] if title else []
    lines.append(f"{'objects':<8} {'count':>6} {'box AP':>7} {'box AP50':>9} {'mask AP':>8} {'mask AP50':>10}")
    for name in ("all", "static", "moving"):
        r = report[name]
        lines.append(
            f"{name:<8} {r['objects']:>6} {r['box']['AP']:>7.3f} {r['box']['AP50']:>9.3f} "
            f"{r['mask']['AP']:>8.3f} {r['mask']['AP50']:>10.3f}"
        )
    return "\n".join(lines)


def mean_ap(report: dict[str, Any]) -> float:
    """The single number a checkpoint is chosen by: mask AP50 over all objects."""
    v = report["all"]["mask"]["AP50"]
    return float(v) if np.isfinite(v) else 0.0
