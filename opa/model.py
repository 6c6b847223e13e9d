"""The OPA model: segmenter -> dynamics -> generator, rolled out from one frame.

Training objective (paper, Eqs. 2, 10, 11):

    L_con  = ||m_dyn * f_dyn - m_seg * f_seg||^2 + ||x_dyn - x_seg||^2          (2)
    L_pred = ||I_hat - I||^2 + ||I_un - I||^2 + alpha ||u * I_hat - u * I||^2    (10)
    L      = L_pred + c1 L_con + c2 L_seg                                      (11)

x_seg, p_seg = (f_seg, m_seg) on the future frame come from running the
segmenter on the real frame and associating its detections with the
predicted entities by box-centroid proximity (targets detached); u are those
detections' binary masks in the image. L_seg is the Mask R-CNN loss on the
pseudo labels, so the segmenter keeps learning during joint training.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from opa.association import associate
from opa.config import option
from opa.data.clips import largest_visible
from opa.dynamics import Dynamics, DynamicsConfig, cxcywh_to_xyxy, xyxy_to_cxcywh
from opa.generator import Generator, GeneratorConfig, crop, paste
from opa.segmenter import Detections, Segmenter, SegmenterConfig, build_segmenter


@dataclass
class LossConfig:
    c1: float = option(1.0, "weight of L_con (Eq. 11)")
    c2: float = option(1.0, "weight of L_seg (Eq. 11)")
    alpha: float = option(1.0, "weight of the foreground term of L_pred (Eq. 10)")
    con_box: float = option(1.0, "weight of the box term of L_con (boxes are normalised to [0, 1])")
    con_patch: float = option(1e-2, "weight of the masked-feature term of L_con (RoIAlign features are large)")
    seg_frames: Literal["first", "all"] = option(
        "first", "frames whose pseudo labels give L_seg: the input frame only, or every clip frame")


@dataclass
class ModelConfig:
    segmenter: SegmenterConfig = field(default_factory=SegmenterConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    entities: int = option(6, "N: entities tracked per sequence (top detections of the input frame by score)")
    association: Literal["nearest", "hungarian"] = option(
        "nearest", "nearest: each entity takes the nearest detection (the authors'); hungarian: one-to-one")
    gate: float | None = option(0.25, "hungarian: leave pairs farther apart than this (image fraction) unmatched")
    freeze_segmenter: bool = option(False, "keep the segmenter fixed in joint training (off: it trains, as the paper)")


@dataclass
class Entities:
    """The tracked state of N entities per image: x (normalised cxcywh) and p = (f, m)."""

    boxes: torch.Tensor  # (B, N, 4)
    feats: torch.Tensor  # (B, N, C, P, P)
    masks: torch.Tensor  # (B, N, P, P) probabilities
    valid: torch.Tensor  # (B, N) bool
    scores: torch.Tensor  # (B, N)


def _patch_mask(masks28: torch.Tensor, size: int) -> torch.Tensor:
    """Mask R-CNN's 28 x 28 masks at the patch resolution (the authors resized them to 14)."""
    if masks28.shape[-1] == size:
        return masks28
    return F.interpolate(masks28[:, None], size=(size, size), mode="bilinear", align_corners=False)[:, 0]


def select_entities(dets: Sequence[Detections], n: int, image_size: int, patch: int) -> Entities:
    """The top ``n`` detections of each image by score, padded with invalid entities."""
    b = len(dets)
    ref = dets[0].features
    c = ref.shape[1]
    boxes = ref.new_zeros(b, n, 4)
    boxes[..., 2:] = 0.1  # padding: a small box, never drawn (valid is False)
    feats = ref.new_zeros(b, n, c, patch, patch)
    masks = ref.new_zeros(b, n, patch, patch)
    valid = torch.zeros(b, n, dtype=torch.bool, device=ref.device)
    scores = ref.new_zeros(b, n)
    for i, d in enumerate(dets):
        order = torch.argsort(d.scores.detach(), descending=True)[:n]
        k = len(order)
        if k == 0:
            continue
        boxes[i, :k] = xyxy_to_cxcywh(d.boxes[order].float(), image_size)
        feats[i, :k] = d.features[order]
        masks[i, :k] = _patch_mask(d.masks[order], patch)
        valid[i, :k] = True
        scores[i, :k] = d.scores[order].detach()
    return Entities(boxes, feats, masks, valid, scores)


def _gt_at(gt: dict[str, torch.Tensor], t: int, n: int, image_size: int, order: torch.Tensor | None = None
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Ground-truth objects of clip frame ``t`` as N entity slots: normalised cxcywh boxes, masks, visible, order.

    ``order`` (B, N) picks the objects (-1: an empty slot); when not given it is the
    frame's visible objects, largest first. ``gt`` is a clip batch's ``gt`` (see
    :class:`opa.data.clips.ClipDataset`): boxes (B, T, O, 4) xyxy pixels, masks
    (B, T, O, S, S), visible (B, T, O), valid (B, O).
    """
    boxes, masks = gt["boxes"][:, t].float(), gt["masks"][:, t].float()
    vis = gt["visible"][:, t] & gt["valid"]
    if order is None:
        order = largest_visible(gt, t, n)
    idx = order.clamp(min=0)
    sel_boxes = torch.gather(boxes, 1, idx[..., None].expand(-1, -1, 4))
    sel_masks = torch.gather(masks, 1, idx[..., None, None].expand(-1, -1, *masks.shape[-2:]))
    sel_vis = torch.gather(vis, 1, idx) & (order >= 0)
    cxcywh = xyxy_to_cxcywh(sel_boxes, image_size)
    cxcywh = torch.where(sel_vis[..., None], cxcywh, cxcywh.new_tensor([0.5, 0.5, 0.1, 0.1]))
    return cxcywh, sel_masks, sel_vis, order


class OPA(nn.Module):
    """Object-centric video prediction: predicts K frames and the objects in them from one frame.

    With ``oracle`` (the ``opa-oracle`` baseline) the entities are the ground-truth
    objects of the input frame (boxes and masks; features by RoIAlign at those boxes)
    and the future targets of L_con are the same objects' ground truth, in place of the
    segmenter's detections and the centroid association: the upper bound that needs
    annotations, as CVP is in the paper.
    """

    def __init__(self, cfg: ModelConfig, oracle: bool = False, load_init: bool = True):
        super().__init__()
        self.cfg = cfg
        self.oracle = oracle
        # load_init=False: a checkpoint will restore every weight, so the init files need not exist.
        self.segmenter: Segmenter = build_segmenter(cfg.segmenter, load_weights=load_init)
        self.dynamics = Dynamics(cfg.dynamics)
        self.generator = Generator(cfg.generator)
        if cfg.freeze_segmenter:
            self.segmenter.requires_grad_(False)

    @property
    def image_size(self) -> int:
        return self.cfg.segmenter.image_size

    def encode(self, image: torch.Tensor, targets: list[dict[str, torch.Tensor]] | None = None
               ) -> tuple[Entities, dict[str, torch.Tensor]]:
        """Entities of the input frame I^t, and L_seg on its pseudo labels when ``targets`` are given."""
        seg_losses: dict[str, torch.Tensor] = {}
        if targets is not None and not self.cfg.freeze_segmenter:
            dets, seg_losses = self.segmenter.detect_and_losses(image, targets)
        else:
            with torch.set_grad_enabled(torch.is_grad_enabled() and not self.cfg.freeze_segmenter):
                dets = self.segmenter.detect(image)
        ent = select_entities(dets, self.cfg.entities, self.image_size, self.cfg.dynamics.patch_size)
        return ent, seg_losses

    def encode_gt(self, image: torch.Tensor, gt: dict[str, torch.Tensor], t: int = 0,
                  order: torch.Tensor | None = None) -> tuple[Entities, torch.Tensor]:
        """Entities from the ground truth of clip frame ``t`` (oracle): x from the boxes, m from the masks,
        f by the segmenter's RoIAlign at the boxes. Returns them and the chosen objects' indices."""
        n, p = self.cfg.entities, self.cfg.dynamics.patch_size
        boxes, masks, vis, order = _gt_at(gt, t, n, self.image_size, order)
        b = boxes.shape[0]
        xyxy = cxcywh_to_xyxy(boxes, self.image_size)
        feats, _ = self.segmenter.patches(image, list(xyxy))
        feats = feats.view(b, n, *feats.shape[1:])
        m = crop(masks.flatten(0, 1)[:, None], boxes.flatten(0, 1)[:, None], p).view(b, n, p, p)
        ent = Entities(boxes, feats * vis[..., None, None, None], m * vis[..., None, None], vis, vis.float())
        return ent, order

    def step(self, image: torch.Tensor, state: Entities) -> tuple[Entities, dict[str, Any]]:
        """One predicted step: D on the entities (Eq. 1), then G (Eq. 3) from the image I^t."""
        boxes, feats, masks = self.dynamics(state.boxes, state.feats, state.masks, state.valid)
        out = self.generator(image, state.boxes, state.masks, boxes, feats, masks, state.valid)
        nxt = Entities(boxes, feats, masks, state.valid, state.scores)
        out.update({"boxes_in": state.boxes, "boxes": boxes, "boxes_xyxy": cxcywh_to_xyxy(boxes, self.image_size), "masks": masks,
                    "feats": feats, "valid": state.valid, "scores": state.scores})
        return nxt, out

    def rollout(self, image: torch.Tensor, steps: int, gt: dict[str, torch.Tensor] | None = None
                ) -> list[dict[str, Any]]:
        """From one frame (B, 3, S, S), ``steps`` predicted frames; each predicted frame feeds the next step.

        ``gt`` (the clip's ground truth, its frame 0 the input) only for the oracle.
        """
        if self.oracle:
            if gt is None or "masks" not in gt:
                raise ValueError("opa-oracle needs the input frame's ground-truth boxes and masks")
            state, _ = self.encode_gt(image, gt)
        else:
            state, _ = self.encode(image)
        outs = []
        for _ in range(steps):
            state, out = self.step(image, state)
            image = out["I_hat"]
            outs.append(out)
        return outs

    def _future_targets(self, dets: Sequence[Detections], pred: Entities) -> dict[str, torch.Tensor]:
        """x_seg, p_seg of a real future frame's detections, associated with the predicted entities."""
        b, n = pred.valid.shape
        p = self.cfg.dynamics.patch_size
        t_boxes = torch.zeros_like(pred.boxes)
        t_feats = torch.zeros_like(pred.feats)
        t_masks = torch.zeros_like(pred.masks)
        matched = torch.zeros_like(pred.valid)
        for i, d in enumerate(dets):
            det_boxes = xyxy_to_cxcywh(d.boxes.float(), self.image_size)
            idx = associate(pred.boxes[i, :, :2], pred.valid[i], det_boxes[:, :2], self.cfg.association,
                            self.cfg.gate if self.cfg.association == "hungarian" else None)
            ok = idx >= 0
            if ok.any():
                j = idx[ok]
                t_boxes[i, ok] = det_boxes[j]
                t_feats[i, ok] = d.features[j].detach()
                t_masks[i, ok] = _patch_mask(d.masks[j].detach(), p)
                matched[i, ok] = True
        return {"boxes": t_boxes, "feats": t_feats, "masks": t_masks, "matched": matched}

    def _oracle_targets(self, real: torch.Tensor, gt: dict[str, torch.Tensor], t: int, order: torch.Tensor
                        ) -> dict[str, torch.Tensor]:
        """The oracle's x_seg, p_seg: the tracked objects' own ground truth on clip frame ``t``."""
        with torch.no_grad():
            ent, _ = self.encode_gt(real, gt, t, order)
        return {"boxes": ent.boxes, "feats": ent.feats, "masks": ent.masks, "matched": ent.valid}

    def losses(self, frames: torch.Tensor, targets: list[list[dict[str, torch.Tensor]]] | None = None,
               gt: dict[str, torch.Tensor] | None = None) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
        """L (Eq. 11) on a batch of clips (B, 1 + K, 3, S, S); ``targets[t]`` are frame t's pseudo labels.

        ``gt`` (the clips' ground truth) is read by the oracle only.

        Returns the loss terms (``L``, ``L_pred``, ``L_con``, ``L_seg`` and parts) and the rollout.
        """
        lc = self.cfg.loss
        k_steps = frames.shape[1] - 1
        use_seg = targets is not None and lc.c2 > 0 and not self.cfg.freeze_segmenter
        b = frames.shape[0]
        if self.oracle:
            if gt is None or "masks" not in gt:
                raise ValueError("opa-oracle trains on ground-truth boxes and masks; the clips have none")
            state, order = self.encode_gt(frames[:, 0], gt)
            seg = self.segmenter.losses(frames[:, 0], targets[0]) if use_seg else {}
        else:
            state, seg = self.encode(frames[:, 0], targets[0] if use_seg else None)
        seg_terms = [seg] if seg else []
        # The real future frames' detections only pick targets (no gradient): one batched pass.
        with torch.no_grad():
            future = self.segmenter.detect(frames[:, 1:].flatten(0, 1)) if k_steps and not self.oracle else []
        image = frames[:, 0]
        l_pred, l_con, l_fg, l_box, l_patch = [], [], [], [], []
        outs = []
        for k in range(1, k_steps + 1):
            state, out = self.step(image, state)
            real = frames[:, k]
            if self.oracle:
                tgt = self._oracle_targets(real, gt, k, order)
            else:
                tgt = self._future_targets([future[i * k_steps + (k - 1)] for i in range(b)], state)
            if use_seg and lc.seg_frames == "all":
                seg_terms.append(self.segmenter.losses(real, targets[k]))
            # u: the associated detections' binary masks in the image (Eq. 10).
            m = tgt["matched"].float()[:, :, None, None, None]
            pasted = paste(tgt["masks"].flatten(0, 1)[:, None], tgt["boxes"].flatten(0, 1), real.shape[-2:])
            u = ((pasted.view(*tgt["masks"].shape[:2], 1, *real.shape[-2:]) * m).sum(1) > 0.5).float()
            fg = F.mse_loss(u * out["I_hat"], u * real)
            l_fg.append(fg)
            l_pred.append(F.mse_loss(out["I_hat"], real) + F.mse_loss(out["I_un"], real) + lc.alpha * fg)
            w = tgt["matched"].float()
            denom = w.sum().clamp(min=1.0)
            box_err = ((state.boxes - tgt["boxes"]) ** 2).sum(-1)
            patch_err = ((state.masks[:, :, None] * state.feats - tgt["masks"][:, :, None] * tgt["feats"]) ** 2
                         ).mean(dim=(2, 3, 4))
            l_box.append((box_err * w).sum() / denom)
            l_patch.append((patch_err * w).sum() / denom)
            l_con.append(lc.con_box * l_box[-1] + lc.con_patch * l_patch[-1])
            out["target"] = tgt
            outs.append(out)
            image = out["I_hat"]
        zero = frames.new_zeros(())
        terms = {
            "L_pred": torch.stack(l_pred).mean() if l_pred else zero,
            "L_con": torch.stack(l_con).mean() if l_con else zero,
            "L_con_box": torch.stack(l_box).mean() if l_box else zero,
            "L_con_patch": torch.stack(l_patch).mean() if l_patch else zero,
            "L_fg": torch.stack(l_fg).mean() if l_fg else zero,
            "L_seg": torch.stack([s["L_seg"] for s in seg_terms]).mean() if seg_terms else zero,
        }
        for name in ("L_cls", "L_box", "L_mask", "L_obj", "L_reg"):
            if seg_terms:
                terms[name] = torch.stack([s[name] for s in seg_terms]).mean()
        terms["L"] = terms["L_pred"] + lc.c1 * terms["L_con"] + lc.c2 * terms["L_seg"]
        return terms, outs
