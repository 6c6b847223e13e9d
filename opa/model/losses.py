"""OPA's training objective (paper, Eqs. 2, 10, 11) over a rollout and its targets (opa.model.targets).

    L_con  = ||m_dyn * f_dyn - m_seg * f_seg||^2 + ||x_dyn - x_seg||^2          (2)
    L_pred = ||I_hat - I||^2 + ||I_un - I||^2 + alpha ||u * I_hat - u * I||^2    (10)
    L      = L_pred + c1 L_con + c2 L_seg                                      (11)
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Literal, Sequence

import torch
import torch.nn.functional as F

from opa.config import option
from opa.model.boxes import paste
from opa.model.entities import Entities
from opa.model.targets import Targets

# unroll(image, state, steps, on_step, cams): the rollout (OPA.unroll), calling on_step(k, predicted, out).
Unroll = Callable[..., list[dict[str, Any]]]

SEGMENTER_TERMS = ("L_cls", "L_box", "L_mask", "L_obj", "L_reg")


@dataclass
class LossConfig:
    c1: float = option(1.0, "weight of L_con (Eq. 11)")
    c2: float = option(1.0, "weight of L_seg (Eq. 11)")
    alpha: float = option(1.0, "weight of the foreground term of L_pred (Eq. 10)")
    con_box: float = option(1.0, "weight of the box term of L_con (boxes are normalised to [0, 1])")
    box_loss: Literal["l2", "l1"] = option(
        "l2", "the box term of L_con: l2 = ||x_dyn - x_seg||^2 (Eq. 2), whose best guess where an object may or "
        "may not move is the mean motion, a box moved part way that G paints where the object is in no future; "
        "l1 = |x_dyn - x_seg|, whose best guess is the median: a block that falls in fewer than half of the cases "
        "like it is held, one that falls in more is moved the whole way, and wrongly associated targets pull less")
    con_patch: float = option(1e-2, "weight of the masked-feature term of L_con (RoIAlign features are large)")
    pred_trains_dynamics: bool = option(
        True, "L_pred's gradient reaches D through G (the paper: everything trains jointly); false: D learns where "
        "objects go and what they look like from L_con alone, and L_pred trains G. Measured on the oracle "
        "(docs/results.md): with it on, the rendering stages undid part of what the dynamics stage taught D")


def consistency(pred: Entities, tgt: dict[str, torch.Tensor], box_loss: str = "l2", carried: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """L_con's two terms (Eq. 2) over the entities with an associated target: the squared box error
    ||x_dyn - x_seg||^2 (``box_loss`` l1: the absolute error) and the masked-feature error
    ||m_dyn f_dyn - m_seg f_seg||^2 (a mean per element); where D ``carried`` the features unchanged
    (dynamics.features: carry) the mask error ||m_dyn - m_seg||^2."""
    w = tgt["matched"].float()
    denom = w.sum().clamp(min=1.0)
    if not carried:
        patch_err = ((pred.masks[:, :, None] * pred.feats - tgt["masks"][:, :, None] * tgt["feats"]) ** 2
                     ).mean(dim=(2, 3, 4))
    else:  # features carried (dynamics.features: carry): the masks are what D predicts of the patch
        patch_err = ((pred.masks - tgt["masks"]) ** 2).mean(dim=(2, 3))
    return box_term(pred.boxes, tgt, box_loss), (patch_err * w).sum() / denom


def box_term(boxes: torch.Tensor, tgt: dict[str, torch.Tensor], box_loss: str = "l2") -> torch.Tensor:
    """L_con's box term alone (see :func:`consistency`) for boxes (B, N, 4)."""
    w = tgt["matched"].float()
    diff = boxes - tgt["boxes"]
    box_err = (diff.abs() if box_loss == "l1" else diff ** 2).sum(-1)
    return (box_err * w).sum() / w.sum().clamp(min=1.0)


def prediction_losses(unroll: Unroll, frames: torch.Tensor, state: Entities, targets_at: Targets, lc: LossConfig,
                      carried: bool, cams: Sequence[torch.Tensor] | None = None
                      ) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
    """L_pred (Eq. 10) and c1 L_con (Eq. 2) of a rollout from the entities ``state`` of frame 0.

    ``targets_at(k, predicted)`` gives x_seg, p_seg of real frame k for the predicted
    entities (``boxes``, ``feats``, ``masks``, ``matched``). The foreground term of
    L_pred is the squared error over the pixels under the targets' masks u, divided by
    their area (a mean over the whole image would let alpha weigh next to nothing).
    """
    parts: dict[str, list[torch.Tensor]] = {"L_pred": [], "L_con": [], "L_fg": [], "L_con_box": [],
                                            "L_con_patch": []}

    def on_step(k: int, pred: Entities, out: dict[str, Any]) -> None:
        real = frames[:, k]
        tgt = targets_at(k, pred)
        # u: the associated objects' binary masks in the image (Eq. 10).
        m = tgt["matched"].float()[:, :, None, None, None]
        pasted = paste(tgt["masks"].flatten(0, 1)[:, None], tgt.get("image_boxes", tgt["boxes"]).flatten(0, 1),
                       real.shape[-2:])
        u = ((pasted.view(*tgt["masks"].shape[:2], 1, *real.shape[-2:]) * m).sum(1) > 0.5).float()
        fg = ((u * (out["I_hat"] - real)) ** 2).sum() / (u.sum() * real.shape[1]).clamp(min=1.0)
        parts["L_fg"].append(fg)
        parts["L_pred"].append(F.mse_loss(out["I_hat"], real) + F.mse_loss(out["I_un"], real) + lc.alpha * fg)
        box, patch = consistency(pred, tgt, lc.box_loss, carried)
        parts["L_con_box"].append(box)
        parts["L_con_patch"].append(patch)
        parts["L_con"].append(lc.con_box * box + lc.con_patch * patch)
        out["target"] = tgt

    outs = unroll(frames[:, 0], state, frames.shape[1] - 1, on_step, cams=cams)
    zero = frames.new_zeros(())
    terms = {k: torch.stack(v).mean() if v else zero for k, v in parts.items()}
    terms["L"] = terms["L_pred"] + lc.c1 * terms["L_con"]
    return terms, outs


def dynamics_losses(advance: Callable[[Entities], Entities], state: Entities, targets_at: Targets, steps: int,
                    lc: LossConfig, carried: bool) -> dict[str, torch.Tensor]:
    """c1 L_con (Eq. 2) alone over D's own rollout of ``steps`` steps from ``state`` (each step's prediction
    feeding the next), with ``L_con_box_static``: the box term of holding every box where it was found, what D
    has to beat."""
    first = state
    box, patch, static = [], [], []
    for k in range(1, steps + 1):
        state = advance(state)
        tgt = targets_at(k, state)
        b, p = consistency(state, tgt, lc.box_loss, carried)
        box.append(b)
        patch.append(p)
        with torch.no_grad():
            static.append(box_term(first.boxes, tgt, lc.box_loss))
    terms = {"L_con_box": torch.stack(box).mean(), "L_con_patch": torch.stack(patch).mean(),
             "L_con_box_static": torch.stack(static).mean()}
    terms["L_con"] = lc.con_box * terms["L_con_box"] + lc.con_patch * terms["L_con_patch"]
    terms["L"] = lc.c1 * terms["L_con"]
    return terms


def with_segmentation(terms: dict[str, torch.Tensor], seg: dict[str, torch.Tensor], lc: LossConfig
                      ) -> dict[str, torch.Tensor]:
    """``terms`` with c2 L_seg (Eq. 11), the Mask R-CNN loss on the input frame's pseudo labels, and its parts;
    L_seg is 0 where the segmenter does not learn (``seg`` empty)."""
    terms["L_seg"] = torch.stack([seg["L_seg"]]).mean() if seg else terms["L"].new_zeros(())
    for name in SEGMENTER_TERMS:
        if seg:
            terms[name] = torch.stack([seg[name]]).mean()
    terms["L"] = terms["L"] + lc.c2 * terms["L_seg"]
    return terms
