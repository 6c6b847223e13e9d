"""How good pseudo labels are: pseudo masks scored against the ground-truth masks of a simulated dataset.

Per frame, pseudo masks are matched one-to-one to the visible ground-truth
objects (``match_masks``); ``tally_frame`` adds a frame's matches to a
``QualityTally``, also for the objects that moved and for the rule run on
perfect motion (its ceiling); ``quality_numbers`` turns the counts into rates,
``split_quality`` scores one split, ``format_quality`` prints the table.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from opa.data import store
from opa.data.clips import resize_frame
from opa.motion.hulls import drop_background, frame_hulls, hulls_from_flow, rasterize_hull

if TYPE_CHECKING:
    from opa.motion.pseudo_labels import PseudoLabelConfig

MATCH_IOU = 0.5  # a pseudo mask and a ground-truth object match at IoU >= 0.5 (COCO's loosest AP threshold)
MOVED_DEGREES = 5.0  # an orientation change above this counts as motion even if the centre stays put


def mask_iou(a: list[np.ndarray], b: list[np.ndarray]) -> np.ndarray:
    """IoU matrix (len(a), len(b)) of bool masks of one size."""
    if not a or not b:
        return np.zeros((len(a), len(b)))
    fa = np.stack([m.ravel() for m in a]).astype(np.float32)
    fb = np.stack([m.ravel() for m in b]).astype(np.float32)
    inter = fa @ fb.T
    union = fa.sum(1)[:, None] + fb.sum(1)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def match_masks(pseudo: list[np.ndarray], gt: list[np.ndarray], min_iou: float = MATCH_IOU) -> list[tuple[int, int, float]]:
    """One-to-one matches (pseudo index, gt index, IoU) with IoU >= ``min_iou``, maximising total IoU."""
    iou = mask_iou(pseudo, gt)
    if iou.size == 0:
        return []
    rows, cols = linear_sum_assignment(-iou)
    return [(int(r), int(c), float(iou[r, c])) for r, c in zip(rows, cols) if iou[r, c] >= min_iou]


def rotation_degrees(q1: list[float], q2: list[float]) -> float:
    """Angle of the rotation between two unit quaternions [w, x, y, z], in degrees."""
    d = abs(float(np.dot(np.asarray(q1, float), np.asarray(q2, float))))
    return math.degrees(2 * math.acos(min(1.0, d)))


def moved(obj_t: dict[str, Any], obj_t1: dict[str, Any], scale: tuple[float, float], threshold_px: float) -> bool:
    """Did a ground-truth object truly move between t and t+1?

    Yes when its projected centre moved more than ``threshold_px`` at model
    resolution (the same bar the flow must clear) or its orientation changed
    by more than 5 degrees (a block tipping about its centre moves its pixels
    without moving its centre).
    """
    dx = (obj_t1["center"][0] - obj_t["center"][0]) * scale[0]
    dy = (obj_t1["center"][1] - obj_t["center"][1]) * scale[1]
    if math.hypot(dx, dy) > threshold_px:
        return True
    q1, q2 = obj_t.get("quaternion"), obj_t1.get("quaternion")
    return q1 is not None and q2 is not None and rotation_degrees(q1, q2) > MOVED_DEGREES


@dataclass
class QualityTally:
    """Running counts of :func:`tally_frame`; :func:`quality_numbers` turns them into rates."""

    frames: int = 0
    videos: int = 0
    pseudo: int = 0
    gt: int = 0
    matched: int = 0
    iou_sum: float = 0.0
    gt_moved: int = 0
    matched_moved: int = 0
    iou_sum_moved: float = 0.0
    group_hits: int = 0
    bound_pseudo: int = 0
    bound_matched_moved: int = 0


def is_moving_group(pseudo: np.ndarray, gt: list[np.ndarray], is_moved: list[bool], min_iou: float = MATCH_IOU) -> bool:
    """Is a pseudo mask the mask of one moving object or of touching objects that all move?

    The rule cannot split objects that move together (a falling pair of
    blocks is one connected moving region), so this credits a mask whose IoU
    with the union of the objects it mostly covers (more than half of each
    one's pixels) is >= ``min_iou``, when all of those objects moved.
    """
    covered = [k for k, g in enumerate(gt) if g.any() and (pseudo & g).sum() > 0.5 * g.sum()]
    if not covered or not all(is_moved[k] for k in covered):
        return False
    union = np.logical_or.reduce([gt[k] for k in covered])
    return (pseudo & union).sum() / (pseudo | union).sum() >= min_iou


def perfect_motion_masks(gt: list[np.ndarray], is_moved: list[bool], cfg: PseudoLabelConfig,
                         frame: np.ndarray | None = None) -> list[np.ndarray]:
    """The rule applied to perfect motion: the moving pixels are the visible pixels of the objects that moved.

    ``gt`` holds the visible masks of frame t (at least one) at the stored
    resolution, ``frame`` frame t (stored resolution; needed by ``--split
    motion``, whose colour cue reads it; its affine cue has only this
    constant flow, so there its bound is the paper rule's).
    Their components, minimum area, hulls and ``max_area`` at model
    resolution, as the rule treats flow. These are the masks exactly right
    flow would give, a ceiling in practice (not a strict bound: a flow error
    can split a moving group by luck): the gap to the flow-based masks is the
    flow's, what remains is the rule's (touching objects that move together).
    """
    h, w = gt[0].shape
    moving = np.zeros((cfg.size, cfg.size), bool)
    for g, m in zip(gt, is_moved):
        if m:
            moving |= cv2.resize(g.astype(np.uint8), (cfg.size, cfg.size), interpolation=cv2.INTER_NEAREST) > 0
    flow = np.zeros((cfg.size, cfg.size, 2), np.float32)
    flow[moving, 0] = 2 * cfg.threshold_px + 1
    if cfg.split == "none" or frame is None:
        hulls = hulls_from_flow(flow, cfg.threshold_px, cfg.min_area_px, cfg.connectivity)
    else:
        hulls = frame_hulls(flow, resize_frame(frame, cfg.size), cfg)
    hulls, _ = drop_background(hulls, flow, None, cfg)  # the labels' max_area holds for the ceiling too
    return [rasterize_hull(hull, h, w, (w / cfg.size, h / cfg.size)) for hull in hulls]


def tally_frame(tally: QualityTally, pseudo: list[np.ndarray], objs_t: list[dict], objs_t1: list[dict],
                cfg: PseudoLabelConfig, width: int, height: int, frame: np.ndarray | None = None) -> None:
    """Add one frame's matches to the tally: the pseudo masks of frame t, and the rule on perfect motion.

    ``objs_t``/``objs_t1`` are the ground-truth entries of frames t and t+1
    (``gt.json``), ``width``/``height`` the stored frame size of the masks,
    ``frame`` frame t as stored (for the bound of ``--split motion``).
    """
    by_id = {o["id"]: o for o in objs_t1}
    visible = [o for o in objs_t if o["visible"]]
    gt = [store.decode_mask(o["mask"]) for o in visible]
    scale = (cfg.size / width, cfg.size / height)
    is_moved = [o["id"] in by_id and moved(o, by_id[o["id"]], scale, cfg.threshold_px) for o in visible]
    tally.frames += 1
    tally.pseudo += len(pseudo)
    tally.gt += len(gt)
    tally.gt_moved += sum(is_moved)
    matches = match_masks(pseudo, gt)
    tally.matched += len(matches)
    tally.iou_sum += sum(iou for _, _, iou in matches)
    for _, g, iou in matches:
        if is_moved[g]:
            tally.matched_moved += 1
            tally.iou_sum_moved += iou
    tally.group_hits += sum(is_moving_group(p, gt, is_moved) for p in pseudo)
    if any(is_moved):
        bound = perfect_motion_masks(gt, is_moved, cfg, frame)
        tally.bound_pseudo += len(bound)
        tally.bound_matched_moved += sum(is_moved[g] for _, g, _ in match_masks(bound, gt))


def _ratio(a: float, b: float) -> float | None:
    return a / b if b else None


QUALITY_DEFINITION = (
    "Per frame t, pseudo masks are matched one-to-one to the visible ground-truth masks of frame t (Hungarian "
    "assignment on mask IoU at the stored resolution; a match needs IoU >= 0.5). precision = matched pseudo masks / "
    "all pseudo masks; recall = matched GT objects / visible GT objects; mean_iou over matches. An object 'moved' "
    "between t and t+1 if its projected centre moved more than threshold*size px at model resolution or its "
    "orientation changed more than 5 degrees; moved.precision = pseudo masks matched to a moved object / all pseudo "
    "masks, moved.recall = matched moved objects / moved objects. moved.group_precision also credits a mask with "
    "IoU >= 0.5 against the union of the objects it mostly covers when all of them moved (the rule gives one mask "
    "to touching objects that move together). perfect_motion: the same rule (components, min_area, hulls at model "
    "resolution) run on the ground-truth masks of the moved objects instead of thresholded flow; its moved "
    "precision/recall are what exactly right flow would reach with this rule (a ceiling in practice).")


def quality_numbers(t: QualityTally) -> dict[str, Any]:
    """Precision, recall and mean IoU of the matches, overall, for objects that moved, and the rule's bound."""
    return {
        "videos": t.videos, "frames": t.frames, "pseudo_masks": t.pseudo, "gt_objects": t.gt, "matched": t.matched,
        "precision": _ratio(t.matched, t.pseudo), "recall": _ratio(t.matched, t.gt),
        "mean_iou": _ratio(t.iou_sum, t.matched),
        "moved": {"gt_objects": t.gt_moved, "matched": t.matched_moved,
                  "precision": _ratio(t.matched_moved, t.pseudo), "recall": _ratio(t.matched_moved, t.gt_moved),
                  "mean_iou": _ratio(t.iou_sum_moved, t.matched_moved),
                  "group_precision": _ratio(t.group_hits, t.pseudo)},
        "perfect_motion": {"pseudo_masks": t.bound_pseudo, "matched_moved": t.bound_matched_moved,
                           "precision": _ratio(t.bound_matched_moved, t.bound_pseudo),
                           "recall": _ratio(t.bound_matched_moved, t.gt_moved)},
        "iou_threshold": MATCH_IOU,
        "definition": QUALITY_DEFINITION,
    }


def split_quality(st: store.Store, partials: list[dict[str, Any]], cfg: PseudoLabelConfig, split: str,
                  log: Callable[[str], None] = print) -> dict[str, Any] | None:
    """Agreement of one split's pseudo masks with the ground-truth masks; None where there are none.

    With ``--split motion`` the paper's rule on the same flow is scored too,
    under ``paper_rule``, so that one run shows what splitting gained.
    """
    tally, paper = QualityTally(), QualityTally()
    paper_cfg = dataclasses.replace(cfg, split="none")
    no_masks = 0
    for part in partials:
        gt = st.ground_truth(part["video"])
        if gt is None:
            continue
        if any(o.get("mask") is None for fr in gt["frames"] for o in fr if o["visible"]):
            no_masks += 1  # CVP-style ground truth: centres and fixed boxes, no masks
            continue
        tally.videos += 1
        paper.videos += 1
        w, h = part["width"], part["height"]
        scale = (w / cfg.size, h / cfg.size)
        for fr in part["frames"]:
            t = fr["frame"]
            objs_t, objs_t1 = gt["frames"][t], gt["frames"][t + cfg.gap]
            pseudo = [store.decode_mask(a["segmentation"]) for a in fr["annotations"]]
            frame = st.read_frame(part["video"], t) if cfg.split != "none" else None
            tally_frame(tally, pseudo, objs_t, objs_t1, cfg, w, h, frame)
            if "paper_hulls" in fr:
                masks = [rasterize_hull(np.asarray(q, np.int32), h, w, scale) for q in fr["paper_hulls"]]
                tally_frame(paper, [m for m in masks if m.any()], objs_t, objs_t1, paper_cfg, w, h)
    if no_masks:
        log(f"{split}: {no_masks} video(s) have ground truth without masks (CVP-style); their quality is skipped")
    if tally.videos == 0:
        return None
    out = {"split": split, "rule": cfg.split, **quality_numbers(tally)}
    if paper.frames:
        out["paper_rule"] = {"split": split, "rule": "none", **quality_numbers(paper)}
    return out


def format_quality(quality: dict[str, Any]) -> str:
    """A table of quality numbers: one split's dict (``quality_<split>.json``) or {split: dict or None}."""
    if "precision" in quality:
        quality = {quality.get("split", "all"): quality}

    def f(x: float | None) -> str:
        return "-" if x is None else f"{x:.3f}"

    rows: list[tuple[str, dict | None]] = []
    for split, q in quality.items():
        if q is not None and "paper_rule" in q:  # --split motion: both rules on the same flow
            rows += [(f"{split} ({q['rule']})", q), (f"{split} (none)", q["paper_rule"])]
        else:
            rows.append((split, q))
    w = max([6] + [len(name) for name, _ in rows])
    lines = [
        "pseudo masks vs ground truth, matched one-to-one at IoU >= 0.5 (moved: objects that moved t -> t+1;",
        "group: also credits one mask over touching objects that all moved; bound: the rule on perfect motion;",
        "(motion): touching movers split, (none): the paper's rule on the same flow)",
        f"{'':{w}} {'':>6} {'':>6} {'':>5} {'all objects':^20}   {'moved objects':^38}   {'bound':^13}",
        f"{'split':<{w}} {'frames':>6} {'pseudo':>6} {'GT':>5} {'prec':>6} {'recall':>6} {'mIoU':>6}   "
        f"{'GT':>5} {'prec':>6} {'recall':>6} {'mIoU':>6} {'group':>6}   {'prec':>6} {'recall':>6}",
    ]
    for split, q in rows:
        if q is None:
            lines.append(f"{split:<{w}} (no videos with ground-truth masks)")
            continue
        m, b = q["moved"], q["perfect_motion"]
        lines.append(
            f"{split:<{w}} {q['frames']:>6} {q['pseudo_masks']:>6} {q['gt_objects']:>5} {f(q['precision']):>6} "
            f"{f(q['recall']):>6} {f(q['mean_iou']):>6}   {m['gt_objects']:>5} {f(m['precision']):>6} "
            f"{f(m['recall']):>6} {f(m['mean_iou']):>6} {f(m['group_precision']):>6}   {f(b['precision']):>6} "
            f"{f(b['recall']):>6}")
    return "\n".join(lines)
