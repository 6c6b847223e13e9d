"""The no-factor baseline (Lerer et al. 2016, as the OPA paper compares with it), as a residual on the input frame.

Not object-centric: the whole frame I^t is encoded to one latent z^t, a fully
connected network predicts z^{t+1} = z^t + MLP(z^t) (rolled out in latent space,
Lerer et al.'s latent dynamics), and a deconvolutional decoder D renders each
z^{t+k} as a correction of the input frame: I_hat^{t+k} = clamp(I^t + D(z^{t+k}), 0, 1).
``nofactor-gt`` also gives the MLP the ground-truth boxes of the input frame (N
slots of normalised cx, cy, w, h and a presence flag), the paper's "No-factor (w/
GT bounding boxes)".

Why a residual (issue 18): decoding whole frames, D(z) = sigmoid(...), it spent its
budget learning to paint the scene and predicted a blurred mean image, 1.9-4.4 x
copy-last's MSE after the quickstart's budget, where the paper has it within 11%
of OPA. D's last layer is zero-initialised, as the MLP's already is, so an
untrained model predicts the input frame bit for bit (copy-last, the baseline every
model is scored against) and training only has to learn what changes. Checkpoints
written before this change do not load (their decoder drew frames, not
corrections: the weights are under ``decoder.``, now ``residual.``); retrain them.

Loss: the same L_pred pixel terms as OPA's Eq. 10 without the object parts,
||I_hat^{t+k} - I^{t+k}||^2 over the predicted steps, plus the reconstruction
||clamp(I^t + D(E(I^t)), 0, 1) - I^t||^2 of the input frame: the input's own
latent decodes to no change, which anchors z^t so that the changes come from the
dynamics' steps.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from opa.config import option
from opa.data.clips import gt_since
from opa.model.entities import largest_visible
from opa.model.dynamics import xyxy_to_cxcywh


@dataclass
class NoFactorConfig:
    channels: int = option(64, "widest conv layer of the encoder and decoder")
    latent: int = option(256, "size of the frame latent z")
    hidden: int = option(256, "width of the fully connected dynamics network")
    layers: int = option(4, "hidden layers of the dynamics network")
    boxes: int = option(6, "nofactor-gt: ground-truth box slots given to the dynamics")
    reconstruction: float = option(1.0, "weight of the input-frame reconstruction term (the input's own latent "
                                        "decoding to no correction)")


def _down(cin: int, cout: int) -> nn.Module:
    return nn.Sequential(nn.Conv2d(cin, cout, 4, stride=2, padding=1), nn.ReLU())


def _up(cin: int, cout: int) -> nn.Module:
    return nn.Sequential(nn.ConvTranspose2d(cin, cout, 4, stride=2, padding=1), nn.ReLU())


class NoFactor(nn.Module):
    """Frame -> one latent -> fully connected dynamics -> frame. ``with_boxes``: the nofactor-gt variant."""

    def __init__(self, cfg: NoFactorConfig, image_size: int, with_boxes: bool = False):
        super().__init__()
        if image_size % 16:
            raise ValueError(f"nofactor needs an image size divisible by 16, got {image_size}")
        self.cfg, self.image_size, self.with_boxes = cfg, image_size, with_boxes
        c = cfg.channels
        self.grid = image_size // 16
        widths = [3, c // 4, c // 2, c, c]
        self.encoder = nn.Sequential(*[_down(a, b) for a, b in zip(widths[:-1], widths[1:])], nn.Flatten(),
                                     nn.Linear(c * self.grid ** 2, cfg.latent))
        extra = 5 * cfg.boxes if with_boxes else 0
        dims = [cfg.latent + extra] + [cfg.hidden] * cfg.layers
        mlp: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            mlp += [nn.Linear(a, b), nn.ReLU()]
        mlp.append(nn.Linear(dims[-1], cfg.latent))
        nn.init.zeros_(mlp[-1].weight)
        nn.init.zeros_(mlp[-1].bias)
        self.dynamics = nn.Sequential(*mlp)
        self.expand = nn.Linear(cfg.latent, c * self.grid ** 2)
        rev = widths[::-1]
        # D renders a correction of the input frame, its last layer zero: untrained, I_hat is the input exactly.
        self.residual = nn.Sequential(*[_up(a, b) for a, b in zip(rev[:-2], rev[1:-1])],
                                      nn.ConvTranspose2d(rev[-2], 3, 4, stride=2, padding=1))
        nn.init.zeros_(self.residual[-1].weight)
        nn.init.zeros_(self.residual[-1].bias)

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        if any(k.startswith("decoder.") for k in state_dict):
            raise RuntimeError("a no-factor model from before the residual decoder (it drew whole frames, this one "
                               "draws corrections of the input frame); retrain it")
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    def box_vector(self, gt: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, 5 * slots): the input frame's visible ground-truth boxes, largest first, with presence flags."""
        order = largest_visible(gt, 0, self.cfg.boxes)
        boxes = xyxy_to_cxcywh(gt["boxes"][:, 0].float(), self.image_size)
        sel = torch.gather(boxes, 1, order.clamp(min=0)[..., None].expand(-1, -1, 4))
        present = (order >= 0).float()
        return torch.cat([sel * present[..., None], present[..., None]], -1).flatten(1)

    def decode(self, z: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        """I_hat = clamp(I^t + D(z), 0, 1): the frame latent ``z`` renders as a correction of ``image`` (I^t)."""
        h = self.expand(z).view(z.shape[0], -1, self.grid, self.grid)
        return (image + self.residual(F.relu(h))).clamp(0, 1)

    def rollout(self, image: torch.Tensor, steps: int, gt: dict[str, torch.Tensor] | None = None
                ) -> list[dict[str, Any]]:
        """``steps`` predicted frames from one frame (B, 3, S, S); each step's ``I_hat`` (B, 3, S, S)."""
        return self._run(image, steps, gt)[1]

    def _run(self, image: torch.Tensor, steps: int, gt: dict[str, torch.Tensor] | None
             ) -> tuple[torch.Tensor, list[dict[str, Any]]]:
        extra = None
        if self.with_boxes:
            if gt is None:
                raise ValueError("nofactor-gt needs the input frame's ground-truth boxes")
            extra = self.box_vector(gt).to(image.dtype)
        z = self.encoder(image)
        outs = []
        for _ in range(steps):
            z = z + self.dynamics(z if extra is None else torch.cat([z, extra], 1))
            outs.append({"I_hat": self.decode(z, image)})
        return z, outs

    def losses(self, frames: torch.Tensor, targets: Any = None, gt: dict[str, torch.Tensor] | None = None,
               context: int = 1) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
        """L = mean_k ||I_hat^{t+k} - I^{t+k}||^2 + reconstruction * ||clamp(I^t + D(E(I^t)), 0, 1) - I^t||^2.

        It predicts from the last context frame alone: earlier ones (``context`` > 1) are dropped.
        """
        frames, gt = frames[:, context - 1:], gt_since(gt, context - 1)
        _, outs = self._run(frames[:, 0], frames.shape[1] - 1, gt)
        pred = torch.stack([o["I_hat"] for o in outs], 1) if outs else frames[:, 1:]
        l_pred = F.mse_loss(pred, frames[:, 1:])
        l_rec = F.mse_loss(self.decode(self.encoder(frames[:, 0]), frames[:, 0]), frames[:, 0])
        return {"L": l_pred + self.cfg.reconstruction * l_rec, "L_pred": l_pred, "L_rec": l_rec}, outs
