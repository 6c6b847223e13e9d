"""Objects found by their motion between two real frames, beside the segmenter's (``model.movers``).

At test time the paper's OPA sees one frame, so what the segmenter misses is lost. With two
context frames (``clips.context: 2``) the frame before the input shows what already moves,
and on the falling-stack sets that is where copying the input frame errs: 94% of copy-last's
squared error over the predicted frames 6, 8, 10 lies on the objects that moved between
frames 2 and 4 (the quickstart's hard-look test split; docs/results.md, section "What already moves, found
by the flow between the context frames"),
while the segmenter misses about half of the moving objects on a look it never saw.

The rule is the pseudo labels' own (opa.motion.pseudo_labels: flow, threshold, components, movers
split, convex hulls; the camera's motion taken out where it moves), run on the *backward*
flow from the input frame to the one before, so the masks are the input frame's pixels and
each comes with its motion since that frame (its pixels matched to the frame before). A
detection takes the motion of the mover it overlaps (box IoU above :data:`OVERLAP`), zero where
it overlaps none: what moves is the flow's to say, not the association of two frames'
detections, whose boxes jitter. A mover that overlaps an entity the segmenter found is dropped
(the segmenter's box and mask are the better ones); the rest join the detections with score
:data:`MOVER_SCORE` (ahead of every detection when the top N become entities), their features
RoIAligned by the segmenter at their boxes.
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np
import torch
from torchvision.ops import box_iou

from opa.model.boxes import mask_box
from opa.motion.flow import FlowFn, flow_fn
from opa.motion.hulls import moving_hulls, rasterize_hull
from opa.motion.pseudo_labels import PseudoLabelConfig
from opa.segmenter.model import Detections, Segmenter

MOVER_SCORE = 1.0
OVERLAP = 0.3  # box IoU above which a mover is taken to be an object the segmenter found


# The pseudo labels' rule with a lower threshold and area: here it looks for what already moves between two
# frames a clip's stride apart, not for clean training masks. On the quickstart's hard-look training split (56
# videos, frames 2 -> 4, 58 objects moving; docs/results.md, section "What already moves, found by the flow
# between the context frames") the labels' 1% of the image and 200 px found 24 of them (0.58 of their share of
# copy-last's error), 0.5% and 100 px 49 (0.73), with 24 regions that are no moving object; 0.35% found 54
# with 30 such.
THRESHOLD = 0.005
MIN_AREA = 100 / 112**2


def rule(size: int) -> PseudoLabelConfig:
    """The pseudo labels' rule (flow, threshold, components, movers split, hulls) at the model's image size,
    with the threshold and smallest area above."""
    return PseudoLabelConfig(size=size, threshold=THRESHOLD, min_area=MIN_AREA)


RADIUS = 12  # px at the model's size: the farthest a region is searched for in the frame before


def region_motion(before: np.ndarray, image: np.ndarray, mask: np.ndarray, radius: int = RADIUS) -> np.ndarray:
    """How far the pixels of ``image`` under ``mask`` moved since ``before``: (dx, dy) px, sub-pixel.

    The shift within ``radius`` that best matches them (least squared difference over the mask, OpenCV's
    masked template matching) to ``before``, refined by a parabola through the neighbours of the best: the
    flow inside a plain block follows its edges only and comes out short (a square moved 3 px measured 1.8).
    """
    x0, y0, x1, y1 = mask_box(mask)
    pad = cv2.copyMakeBorder(before, radius, radius, radius, radius, cv2.BORDER_REPLICATE).astype(np.float32)
    search = pad[y0:y1 + 2 * radius, x0:x1 + 2 * radius]
    templ = image[y0:y1, x0:x1].astype(np.float32)
    cost = cv2.matchTemplate(search, templ, cv2.TM_SQDIFF, mask=mask[y0:y1, x0:x1].astype(np.float32))
    iy, ix = np.unravel_index(int(np.argmin(cost)), cost.shape)

    def refine(c: np.ndarray, i: int) -> float:
        if 0 < i < len(c) - 1:
            den = c[i - 1] - 2 * c[i] + c[i + 1]
            if den > 0:
                return float(i + 0.5 * (c[i - 1] - c[i + 1]) / den)
        return float(i)
    found = np.array([refine(cost[iy], ix), refine(cost[:, ix], iy)]) - radius  # where it was in before
    return (-found).astype(np.float32)


def moving_regions(before: np.ndarray, image: np.ndarray, cfg: PseudoLabelConfig, flow: FlowFn
                   ) -> list[tuple[np.ndarray, np.ndarray]]:
    """The moving regions of ``image`` (H, W, 3 uint8) since ``before``: (mask (H, W) bool, motion (2,) px).

    The masks are the pseudo labels' rule on the backward flow (``image`` to ``before``), so they are
    ``image``'s pixels, without what its background limits drop (a region over ``max_area`` of the frame, or
    one moving as the camera does); ``motion`` is (dx, dy), how far each region moved (:func:`region_motion`).
    """
    hulls = moving_hulls(flow(image, before), image, cfg).hulls
    h, w = image.shape[:2]
    return [(m, region_motion(before, image, m)) for m in (rasterize_hull(hull, h, w) for hull in hulls) if m.any()]


def _uint8(images: torch.Tensor) -> list[np.ndarray]:
    """(B, 3, S, S) floats in [0, 1] as the uint8 (S, S, 3) frames they were read from."""
    return list(images.detach().float().mul(255).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy())


@torch.no_grad()
def find_movers(segmenter: Segmenter, before: torch.Tensor, images: torch.Tensor, limit: int,
                flow: FlowFn | None = None, res: int = 28) -> list[Detections]:
    """Per image of ``images`` (B, 3, S, S), at most ``limit`` of its moving regions since ``before`` as
    :class:`Detections` (largest first): boxes from the masks, ``MOVER_SCORE``, the masks cropped to the
    boxes at the segmenter's mask size, features by the segmenter's RoIAlign there, ``motion`` in pixels."""
    size = images.shape[-1]
    cfg = rule(size)
    flow = flow or flow_fn(cfg.flow)
    found = []
    for b, a in zip(_uint8(before), _uint8(images)):
        regions = sorted(moving_regions(b, a, cfg, flow), key=lambda r: -int(r[0].sum()))[:limit]
        found.append(regions)
    boxes = [torch.tensor([mask_box(m) for m, _ in regions], dtype=torch.float32).reshape(-1, 4) for regions in found]
    feats, _ = segmenter.patches(images, boxes)
    out, row = [], 0
    for regions, bx in zip(found, boxes):
        n = len(regions)
        masks = torch.zeros(n, res, res)
        for i, (m, _) in enumerate(regions):
            x0, y0, x1, y1 = bx[i].tolist()
            crop = torch.from_numpy(m[int(y0):int(y1), int(x0):int(x1)].astype(np.float32))[None, None]
            masks[i] = torch.nn.functional.interpolate(crop, size=(res, res), mode="area")[0, 0]
        motion = torch.from_numpy(np.stack([mo for _, mo in regions])) if n else torch.zeros(0, 2)
        out.append(Detections(boxes=bx, scores=torch.full((n,), MOVER_SCORE), masks=masks,
                              features=feats[row:row + n].float(), motion=motion))
        row += n
    return out


def merge(dets: Detections, movers: Detections, min_score: float = 0.0) -> Detections:
    """``dets`` with the motion the ``movers`` measured, and with the movers that overlap none of the entities
    (the detections scoring at least ``min_score``) appended (``by_motion``).

    A detection takes the motion of the mover it overlaps most (box IoU above :data:`OVERLAP`); one that
    overlaps none did not move (zero): the flow, not the association of two frames' detections (whose boxes
    jitter by a pixel or two), says what moves.
    """
    n = len(dets)
    motion = torch.zeros(n, 2)
    keep = torch.ones(len(movers), dtype=torch.bool)
    if len(movers) and n:
        iou = box_iou(dets.boxes.detach().float().cpu(), movers.boxes.float().cpu())
        best, which = iou.max(1)
        hit = best > OVERLAP
        motion[hit] = movers.motion.float().cpu()[which[hit]]
        entity = (dets.scores.detach().cpu() >= min_score)
        if entity.any():
            keep = iou[entity].max(0).values <= OVERLAP
    movers = Detections(movers.boxes[keep], movers.scores[keep], movers.masks[keep], movers.features[keep],
                        motion=movers.motion[keep])
    dev, res = dets.boxes.device, dets.masks.shape[-1]
    masks = movers.masks.float()
    if len(movers) and masks.shape[-1] != res:
        masks = torch.nn.functional.interpolate(masks[:, None], size=(res, res), mode="bilinear",
                                                align_corners=False)[:, 0]
    return Detections(boxes=torch.cat([dets.boxes.detach().float(), movers.boxes.to(dev)]),
                      scores=torch.cat([dets.scores.float(), movers.scores.to(dev)]),
                      masks=torch.cat([dets.masks.float(), masks.to(dev)]),
                      features=torch.cat([dets.features.float(), movers.features.to(dev).float()]),
                      motion=torch.cat([motion, movers.motion.float().cpu()]).to(dev),
                      by_motion=torch.cat([torch.zeros(n, dtype=torch.bool),
                                           torch.ones(len(movers), dtype=torch.bool)]).to(dev))


def without_movers(dets: Detections) -> Detections:
    """``dets`` less the rows found by their motion (``by_motion``), the motion of the rest kept."""
    if dets.by_motion is None:
        return dets
    keep = ~dets.by_motion
    return Detections(dets.boxes[keep], dets.scores[keep], dets.masks[keep], dets.features[keep],
                      motion=None if dets.motion is None else dets.motion[keep], by_motion=dets.by_motion[keep])


def with_movers(segmenter: Segmenter, dets: Sequence[Detections], before: torch.Tensor, images: torch.Tensor,
                limit: int, min_score: float) -> list[Detections]:
    """:func:`merge` of each image's detections with its movers since ``before``."""
    return [merge(d, m, min_score) for d, m in zip(dets, find_movers(segmenter, before, images, limit))]
