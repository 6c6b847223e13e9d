"""The dynamics model D (paper, section "Dynamics Prediction", Eq. 1).

    x_dyn^{t+1}, p_dyn^{t+1} = D(x_seg^t, p_seg^t)

Each entity's box x and patch p = (f, m) (RoIAlign features, 256 x 14 x 14,
and mask, 1 x 14 x 14) are encoded to a latent; a fully connected network
maps it to the next latent; decoders give the next box and a residual update
of the patch. Entities are independent (as the authors'), except for the
optional ``interaction: mean`` which also feeds each entity the mean latent of
the others — a cheap way to let a falling block know about its neighbours.
With ``velocity`` the state also carries each entity's last centre motion
(x^t - x^{t-1}, zero at the input frame), a second-order D.

Boxes are ``(cx, cy, w, h)`` normalised by the image size, so one model
serves any resolution.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from opa.config import option


@dataclass
class DynamicsConfig:
    feature_channels: int = option(256, "RoIAlign feature channels of a patch (Mask R-CNN: 256)")
    patch_size: int = option(14, "patch resolution (the paper's patch size 14)")
    latent: int = option(64, "latent size per entity (the authors: 64)")
    hidden: int = option(64, "width of the fully connected network")
    layers: int = option(4, "hidden layers of the fully connected network (the paper: 4)")
    resize: bool = option(False, "let box width/height change (the authors kept them fixed)")
    interaction: Literal["none", "mean"] = option("none", "none: entities independent; mean: add the others' mean latent")
    velocity: bool = option(
        False, "feed D each entity's last predicted centre motion (zero at the first step), so that it can "
        "accelerate: a block falling from rest moves 1 : 3 : 5 over three steps, and a D that sees only the box "
        "and patch tends to one speed, too fast at the first step and too slow at the last")


def xyxy_to_cxcywh(boxes: torch.Tensor, size: int | float) -> torch.Tensor:
    """Pixel ``(x0, y0, x1, y1)`` to normalised ``(cx, cy, w, h)``."""
    x0, y0, x1, y1 = boxes.unbind(-1)
    return torch.stack([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0], -1) / size


def cxcywh_to_xyxy(boxes: torch.Tensor, size: int | float) -> torch.Tensor:
    """Normalised ``(cx, cy, w, h)`` to pixel ``(x0, y0, x1, y1)``."""
    cx, cy, w, h = boxes.unbind(-1)
    return torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], -1) * size


class PatchEncoder(nn.Module):
    """257 x 14 x 14 patch -> latent (the authors' conv/pool stack)."""

    def __init__(self, in_ch: int, latent: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_ch, 128, 3, padding=1), nn.ReLU(), nn.MaxPool2d(3, 2),
            nn.Conv2d(128, 128, 3, padding=1), nn.ReLU(), nn.MaxPool2d(3, 2),
            nn.Conv2d(128, latent, 3, padding=1), nn.AdaptiveAvgPool2d(1),
        )

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        return self.net(p).flatten(1)


class PatchDecoder(nn.Module):
    """Latent -> patch update: transposed convs 1 -> 4 -> 7 -> 14; last layer zero so D starts as identity."""

    def __init__(self, latent: int, out_ch: int, patch_size: int):
        super().__init__()
        self.patch_size = patch_size
        self.net = nn.Sequential(
            nn.ConvTranspose2d(latent, 128, 4), nn.ReLU(),  # 1 -> 4
            nn.ConvTranspose2d(128, 128, 3, stride=2, padding=1), nn.ReLU(),  # 4 -> 7
            nn.ConvTranspose2d(128, out_ch, 4, stride=2, padding=1),  # 7 -> 14
        )
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        out = self.net(z[:, :, None, None])
        if out.shape[-1] != self.patch_size:
            out = nn.functional.interpolate(out, size=self.patch_size, mode="bilinear", align_corners=False)
        return out


class Dynamics(nn.Module):
    """D: (box, patch) of N entities at t -> (box, patch) at t+1 (Eq. 1)."""

    def __init__(self, cfg: DynamicsConfig):
        super().__init__()
        self.cfg = cfg
        ch = cfg.feature_channels + 1  # features and mask
        self.encoder = PatchEncoder(ch, cfg.latent)
        inp = cfg.latent + 4 + (cfg.latent if cfg.interaction == "mean" else 0) + (2 if cfg.velocity else 0)
        layers: list[nn.Module] = [nn.Linear(inp, cfg.hidden), nn.ReLU()]
        for _ in range(cfg.layers):
            layers += [nn.Linear(cfg.hidden, cfg.hidden), nn.ReLU()]
        self.mlp = nn.Sequential(*layers)
        self.to_latent = nn.Linear(cfg.hidden, cfg.latent)
        self.to_box = nn.Linear(cfg.hidden, 4)
        nn.init.zeros_(self.to_box.weight)  # start from "nothing moves"
        nn.init.zeros_(self.to_box.bias)
        self.decoder = PatchDecoder(cfg.latent, ch, cfg.patch_size)
        # An ablation, not a config: boxes held where they are (``opa evaluate --baselines static``
        # asks whether D's motion is worth anything beyond what G does with the objects in place).
        self.hold_boxes = False

    def forward(self, boxes: torch.Tensor, feats: torch.Tensor, masks: torch.Tensor,
                valid: torch.Tensor | None = None, velocity: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step.

        boxes (B, N, 4) normalised cxcywh; feats (B, N, C, P, P); masks (B, N, P, P) probabilities;
        valid (B, N) bool; velocity (B, N, 2) the centres' last motion (read only with
        ``cfg.velocity``; None: at rest). Returns next boxes, features and masks (mask in [0, 1]).
        """
        b, n = boxes.shape[:2]
        p = self.cfg.patch_size
        patch = torch.cat([feats, masks[:, :, None]], 2).flatten(0, 1)  # (B*N, C+1, P, P)
        z = self.encoder(patch).view(b, n, -1)
        inputs = [z, boxes]
        if self.cfg.interaction == "mean":
            w = (valid if valid is not None else torch.ones(b, n, dtype=torch.bool, device=z.device)).float()
            total = (z * w[..., None]).sum(1, keepdim=True)
            others = (total - z * w[..., None]) / (w.sum(1, keepdim=True)[..., None] - w[..., None]).clamp(min=1)
            inputs.append(others)
        if self.cfg.velocity:
            v = boxes.new_zeros(b, n, 2) if velocity is None else velocity.to(boxes.dtype)
            # x10: a step's motion is ~0.01-0.05 of the image, the other inputs are ~0.1-1.
            inputs.append(10 * v)
        h = self.mlp(torch.cat(inputs, -1))
        dbox = self.to_box(h)
        if self.hold_boxes:
            dbox = torch.zeros_like(dbox)
        if self.cfg.resize:
            wh = boxes[..., 2:] * torch.exp(dbox[..., 2:].clamp(-2, 2))
        else:
            wh = boxes[..., 2:]
        next_boxes = torch.cat([boxes[..., :2] + dbox[..., :2], wh], -1)
        dpatch = self.decoder(self.to_latent(h).flatten(0, 1)).view(b, n, -1, p, p)
        next_feats = feats + dpatch[:, :, :-1]
        # The mask is updated in logit space so it stays a probability.
        logit = torch.logit(masks.clamp(1e-4, 1 - 1e-4))
        next_masks = torch.sigmoid(logit + dpatch[:, :, -1])
        if valid is not None:
            keep = valid[..., None]
            next_boxes = torch.where(keep, next_boxes, boxes)
            next_feats = torch.where(keep[..., None, None], next_feats, feats)
            next_masks = torch.where(keep[..., None], next_masks, masks)
        return next_boxes, next_feats, next_masks
