"""The image generator G (paper, section "Image Generation", Eqs. 3-9).

    I_hat^{t+1} = G(I^t, x_seg^t, m_seg^t, x_dyn^{t+1}, p_dyn^{t+1})            (3)
    M = gamma(m, x)                                                           (4)
    I_obj   = sum_i gamma(m_dyn,i * F(f_dyn,i), x_dyn,i)                        (5)
    M_back  = 1 - sum_i M_seg,i^t - sum_i M_dyn,i^{t+1}                          (6)
    I_back  = M_back * I^t                                                    (7)
    M_synth = 1 - M_back - sum_i M_dyn,i^{t+1}                                 (8)
    I_synth = M_synth * Psi(I_obj, I_back)                                    (9)
    I_un    = I_back + I_obj + I_synth, and a refinement network gives I_hat.

gamma pastes a patch-space map into the image at a box by an affine
``grid_sample``, so gradients reach the boxes as well as the patches. Where
object masks overlap, their weights are normalised so they never sum past 1
(the authors used a softmax with a background logit for the same reason).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.ops import roi_align

from opa.config import option


@dataclass
class GeneratorConfig:
    feature_channels: int = option(256, "patch feature channels decoded by F")
    hourglass_features: int = option(32, "features of the hourglass networks Psi and the refiner")
    hourglass_depth: int = option(2, "down/up-sampling levels of each hourglass")
    refine: bool = option(True, "refine I_un with a second hourglass (the paper); off: I_hat = I_un")
    appearance: Literal["features", "features+pixels"] = option(
        "features", "what F decodes: the patch features (the paper), or the features beside the input frame's "
        "pixels under the entity's box, as a residual on them (G then starts as copy-last)")
    pixel_size: int = option(
        0, "features+pixels: the resolution of the pixel crop F corrects and G pastes; 0 = the patch size (14). "
        "A 14 px patch pasted into a 50 px box is a blur before anything moves: 56 keeps the object's detail")
    refine_background: bool = option(
        True, "the refinement network may change every pixel (the paper); false: it only changes pixels that "
        "are not background copied from the input (1 - M_back), so the background stays an exact copy")


def paste(patch: torch.Tensor, boxes: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """gamma (Eq. 4): patch-space maps (M, C, P, P) into (M, C, H, W) images at normalised cxcywh boxes.

    Pixels outside the box are zero. Differentiable in both ``patch`` and ``boxes``.
    """
    m = patch.shape[0]
    h, w = size
    # In float32 even under bf16 autocast: a bfloat16 transform misplaces a small box by ~0.3 px.
    patch = patch.float()
    cx, cy, bw, bh = boxes.float().unbind(-1)
    bw, bh = bw.clamp(min=1e-3), bh.clamp(min=1e-3)
    theta = torch.zeros(m, 2, 3, dtype=torch.float32, device=patch.device)
    # Output coordinate u in [-1, 1] samples the patch at (u - centre) / half-size.
    theta[:, 0, 0] = 1 / bw
    theta[:, 0, 2] = -(2 * cx - 1) / bw
    theta[:, 1, 1] = 1 / bh
    theta[:, 1, 2] = -(2 * cy - 1) / bh
    grid = F.affine_grid(theta, [m, patch.shape[1], h, w], align_corners=False)
    return F.grid_sample(patch, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


class FeatureToPixels(nn.Module):
    """F: patch features -> RGB patch (conv 3x3 256 -> 64 -> 16 -> 3, sigmoid; the authors').

    With ``pixels`` (the input frame's RGB under the box, same patch size) F also
    sees them and predicts a correction in logit space, zero at start, so an
    untrained F reproduces the object as it was.
    """

    def __init__(self, in_ch: int, pixel_channels: int = 0):
        super().__init__()
        self.uses_pixels = pixel_channels > 0
        self.net = nn.Sequential(
            nn.Conv2d(in_ch + pixel_channels, 64, 3, padding=1), nn.ReLU(),
            nn.Conv2d(64, 16, 3, padding=1), nn.ReLU(),
            nn.Conv2d(16, 3, 3, padding=1),
        )
        if self.uses_pixels:
            nn.init.zeros_(self.net[-1].weight)
            nn.init.zeros_(self.net[-1].bias)

    def forward(self, f: torch.Tensor, pixels: torch.Tensor | None = None) -> torch.Tensor:
        """RGB patches from features (M, C, P, P); with pixels (M, 3, Q, Q), Q >= P, at Q x Q."""
        if not self.uses_pixels:
            return torch.sigmoid(self.net(f))
        p = f.shape[-1]
        small = pixels if pixels.shape[-1] == p else F.interpolate(pixels, size=(p, p), mode="area")
        correction = self.net(torch.cat([f, small], 1))
        if pixels.shape[-1] != p:
            correction = F.interpolate(correction, size=pixels.shape[-2:], mode="bilinear", align_corners=False)
        return torch.sigmoid(torch.logit(pixels.clamp(1e-3, 1 - 1e-3)) + correction)


def crop(image: torch.Tensor, boxes: torch.Tensor, patch: int) -> torch.Tensor:
    """The pixels of ``image`` (B, 3, H, W) under normalised cxcywh ``boxes`` (B, N, 4): (B*N, 3, P, P)."""
    b, n = boxes.shape[:2]
    h, w = image.shape[-2:]
    cx, cy, bw, bh = boxes.unbind(-1)
    xyxy = torch.stack([(cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h], -1)
    idx = torch.arange(b, device=image.device, dtype=image.dtype)[:, None, None].expand(b, n, 1)
    rois = torch.cat([idx, xyxy.to(image.dtype)], -1).flatten(0, 1)
    return roi_align(image, rois, output_size=patch, spatial_scale=1.0, sampling_ratio=2, aligned=True)


class Hourglass(nn.Module):
    """A small hourglass (encoder-decoder with skips), after Newell et al.; any input size."""

    def __init__(self, in_ch: int, out_ch: int, features: int, depth: int):
        super().__init__()
        self.inp = nn.Sequential(nn.Conv2d(in_ch, features, 3, padding=1), nn.ReLU())
        self.down = nn.ModuleList(
            nn.Sequential(nn.Conv2d(features, features, 3, stride=2, padding=1), nn.ReLU()) for _ in range(depth))
        self.skip = nn.ModuleList(nn.Conv2d(features, features, 1) for _ in range(depth))
        self.up = nn.ModuleList(
            nn.Sequential(nn.Conv2d(features, features, 3, padding=1), nn.ReLU()) for _ in range(depth))
        self.out = nn.Conv2d(features, out_ch, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.inp(x)
        skips = []
        for down, skip in zip(self.down, self.skip):
            skips.append(skip(h))
            h = down(h)
        for up, s in zip(self.up, reversed(skips)):
            h = F.interpolate(h, size=s.shape[-2:], mode="bilinear", align_corners=False)
            h = up(h + s)
        return self.out(h)


def _normalise(masks: torch.Tensor) -> torch.Tensor:
    """Per-pixel object weights (B, N, 1, H, W) scaled so their sum never exceeds 1."""
    total = masks.sum(1, keepdim=True)
    return masks / total.clamp(min=1.0)


class Generator(nn.Module):
    """G (Eq. 3): composes the next frame from the background, object pixels and synthesised holes."""

    def __init__(self, cfg: GeneratorConfig):
        super().__init__()
        self.cfg = cfg
        self.to_pixels = FeatureToPixels(cfg.feature_channels, 3 if cfg.appearance == "features+pixels" else 0)
        self.psi = Hourglass(6, 3, cfg.hourglass_features, cfg.hourglass_depth)
        self.refiner = Hourglass(3, 3, cfg.hourglass_features, cfg.hourglass_depth) if cfg.refine else None
        if self.refiner is not None:
            # Start as the identity (I_hat = I_un): refinement learns edges, not dynamics.
            nn.init.zeros_(self.refiner.out.weight)
            nn.init.zeros_(self.refiner.out.bias)

    def forward(self, image: torch.Tensor, seg_boxes: torch.Tensor, seg_masks: torch.Tensor,
                dyn_boxes: torch.Tensor, dyn_feats: torch.Tensor, dyn_masks: torch.Tensor,
                valid: torch.Tensor) -> dict[str, Any]:
        """image I^t (B, 3, H, W); boxes (B, N, 4) normalised cxcywh; masks (B, N, P, P); feats (B, N, C, P, P).

        Returns every part of Eqs. 4-9: ``I_hat``, ``I_un``, ``I_obj``, ``I_back``, ``I_synth``,
        ``M_back``, ``M_synth``, ``M_dyn`` (B, N, 1, H, W), ``M_seg``.
        """
        b, n = dyn_boxes.shape[:2]
        h, w = image.shape[-2:]
        v = valid.float()[:, :, None, None, None]
        m_seg = paste(seg_masks.flatten(0, 1)[:, None], seg_boxes.flatten(0, 1), (h, w)).view(b, n, 1, h, w) * v
        m_dyn = paste(dyn_masks.flatten(0, 1)[:, None], dyn_boxes.flatten(0, 1), (h, w)).view(b, n, 1, h, w) * v
        pixels = (crop(image, seg_boxes, self.cfg.pixel_size or dyn_feats.shape[-1])
                  if self.to_pixels.uses_pixels else None)
        rgb = self.to_pixels(dyn_feats.flatten(0, 1), pixels)  # F(f_dyn), (B*N, 3, P, P)
        obj = paste(rgb, dyn_boxes.flatten(0, 1), (h, w)).view(b, n, 3, h, w)
        weight = _normalise(m_dyn)
        i_obj = (weight * obj).sum(1)  # Eq. 5
        m_dyn_sum = weight.sum(1)
        m_back = (1 - _normalise(m_seg).sum(1) - m_dyn_sum).clamp(0, 1)  # Eq. 6
        i_back = m_back * image  # Eq. 7
        m_synth = (1 - m_back - m_dyn_sum).clamp(0, 1)  # Eq. 8
        i_synth = m_synth * torch.sigmoid(self.psi(torch.cat([i_obj, i_back], 1)))  # Eq. 9
        i_un = i_back + i_obj + i_synth
        if self.refiner is None:
            i_hat = i_un
        elif self.cfg.refine_background:
            i_hat = (i_un + self.refiner(i_un)).clamp(0, 1)
        else:
            i_hat = (i_un + (1 - m_back) * self.refiner(i_un)).clamp(0, 1)
        return {"I_hat": i_hat, "I_un": i_un, "I_obj": i_obj, "I_back": i_back, "I_synth": i_synth,
                "M_back": m_back, "M_synth": m_synth, "M_dyn": m_dyn, "M_dyn_weighted": weight, "M_seg": m_seg}
