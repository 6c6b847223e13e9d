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

The paper's G resamples an object twice (features cropped into a patch, the patch
pasted at the predicted box) and fills what objects uncover with Psi once Psi has
learnt to. ``appearance: warp`` draws each object and its mask straight from I^t by
one warp from its box to the predicted one (F's correction added), ``mask_edges:
guided`` sharpens the masks on I^t's own edges first, and ``fill`` picks Psi or
OpenCV's inpainting for M_synth.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from opa.model.boxes import crop, on_rows, paste, warp
from opa.config import option


@dataclass
class GeneratorConfig:
    feature_channels: int = option(256, "patch feature channels decoded by F")
    hourglass_features: int = option(32, "features of the hourglass networks Psi and the refiner")
    hourglass_depth: int = option(2, "down/up-sampling levels of each hourglass")
    refine: bool = option(True, "refine I_un with a second hourglass (the paper); off: I_hat = I_un")
    appearance: Literal["features", "warp"] = option(
        "features", "what F decodes: the patch features (the paper); warp: the object "
        "and its mask are drawn straight from the frame G copies from by one resampling from the entity's box "
        "there to its predicted box (boxes.warp: exact for a box that stays or moves whole pixels), F's "
        "correction added on top, and the frame composed as a residual on that frame (an untrained G with the "
        "boxes held returns it bit for bit). D's predicted mask then trains through L_con only")
    correct: bool = option(
        True, "warp: F adds a learnt correction to each warped object (lighting, a turning face); false: the "
        "object is the warped input alone, so G has nothing trained to blur it with where the motion is unsure")
    mask_edges: Literal["none", "guided"] = option(
        "none", "warp: what is done to the input masks (the 14 px patch masks pasted at their boxes, soft over "
        "2-4 px) before they move. guided: sharpened on the frame's own edges by a guided filter (He et al. "
        "2010), so a pasted edge follows the object's outline")
    mask_size: int = option(
        14, "the resolution of the input-frame masks G pastes at their boxes (M_seg, Eq. 4) and, with warp, moves: "
        "14 = D's patch masks (the authors'); 28 = Mask R-CNN's own 28 x 28 masks, so a pasted edge follows the "
        "object's outline in a 50 px box rather than a 14 px blur of it (D still reads 14)")
    guided_radius: int = option(2, "mask_edges guided: the filter's window radius in pixels")
    guided_eps: float = option(1e-3, "mask_edges guided: its regulariser (intensity variance below it is smoothed)")
    fill: Literal["psi", "inpaint"] = option(
        "psi", "what fills the pixels objects uncover (M_synth, Eq. 9): Psi, the hourglass on I_obj and I_back "
        "(the paper); inpaint: OpenCV's inpainting (Telea's) of the frame with the objects' footprints removed "
        "(no weights, so right from the first step)")
    inpaint_radius: int = option(3, "cv2.inpaint's neighbourhood radius in pixels")
    refine_background: bool = option(
        True, "the refinement network may change every pixel (the paper); false: it only changes pixels that "
        "are not background copied from the input (1 - M_back), so the background stays an exact copy")


class FeatureToPixels(nn.Module):
    """F: patch features -> RGB patch (conv 3x3 256 -> 64 -> 16 -> 3, sigmoid; the authors').

    With ``pixel_channels`` (the ``warp`` appearance) F also reads the input frame's pixels under the
    box and gives a correction to them, zero at start, so an untrained F reproduces the object as it was.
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

    def correction(self, f: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
        """(M, 3, P, P): F's additive change to an object's pixels, from its features and its pixels (M, 3, P, P);
        zero at start (the ``warp`` appearance adds it to the warped object)."""
        return self.net(torch.cat([f, pixels], 1))

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        """RGB patches from features (M, C, P, P)."""
        return torch.sigmoid(self.net(f))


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


def guided_filter(guide: torch.Tensor, src: torch.Tensor, radius: int, eps: float) -> torch.Tensor:
    """He et al.'s guided filter: ``src`` (B, M, H, W) smoothed but with the edges of ``guide`` (B, 1, H, W).

    Per window q = a I + b, a = cov(I, p) / (var(I) + eps), b = mean(p) - a mean(I), and the
    window means of a and b applied at each pixel; box means by average pooling.
    """
    def box(x: torch.Tensor) -> torch.Tensor:
        return F.avg_pool2d(x, 2 * radius + 1, stride=1, padding=radius, count_include_pad=False)

    mean_i, mean_p = box(guide), box(src)
    a = (box(guide * src) - mean_i * mean_p) / (box(guide * guide) - mean_i ** 2 + eps)
    b = mean_p - a * mean_i
    return (box(a) * guide + box(b)).clamp(0, 1)


def inpaint(image: torch.Tensor, hole: torch.Tensor, radius: int) -> torch.Tensor:
    """``image`` (B, 3, H, W) with the pixels where ``hole`` (B, H, W) is true filled by cv2.inpaint (Telea's).

    No gradient (OpenCV works on 8-bit copies); what is not a hole comes back as it was in 8 bits,
    which is why callers take only the holes from it.
    """
    import cv2

    flag = cv2.INPAINT_TELEA
    rgb = (image.detach().float().clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
    masks = hole.detach().cpu().numpy().astype(np.uint8)
    out = [cv2.inpaint(np.ascontiguousarray(x), m, radius, flag) if m.any() else x for x, m in zip(rgb, masks)]
    return torch.from_numpy(np.stack(out)).to(image.device).permute(0, 3, 1, 2).float() / 255


def inpaint_around(image: torch.Tensor, footprint: torch.Tensor, radius: int) -> torch.Tensor:
    """``image`` (B, 3, H, W) inpainted (:func:`inpaint`) where ``footprint`` (B, 1, H, W; objects' masks, soft
    or not) covers it, a pixel wider than its soft edges, so the inpainting reads only pixels no object covers:
    filling from the object that left would paint it back as a smear."""
    hole = F.max_pool2d((footprint > 0.05).float(), 3, stride=1, padding=1)[:, 0] > 0
    return inpaint(image, hole, radius)


def _normalise(masks: torch.Tensor) -> torch.Tensor:
    """Per-pixel object weights (B, N, 1, H, W) scaled so their sum never exceeds 1."""
    total = masks.sum(1, keepdim=True)
    return masks / total.clamp(min=1.0)


class Generator(nn.Module):
    """G (Eq. 3): composes the next frame from the background, object pixels and synthesised holes."""

    def __init__(self, cfg: GeneratorConfig):
        super().__init__()
        self.cfg = cfg
        self.warps = cfg.appearance == "warp"
        self.to_pixels = FeatureToPixels(cfg.feature_channels, 0 if cfg.appearance == "features" else 3)
        self.psi = Hourglass(6, 3, cfg.hourglass_features, cfg.hourglass_depth) if cfg.fill == "psi" else None
        self.refiner = Hourglass(3, 3, cfg.hourglass_features, cfg.hourglass_depth) if cfg.refine else None
        if self.refiner is not None:
            # Start as the identity (I_hat = I_un): refinement learns edges, not dynamics.
            nn.init.zeros_(self.refiner.out.weight)
            nn.init.zeros_(self.refiner.out.bias)

    def fill(self, image: torch.Tensor, i_obj: torch.Tensor, i_back: torch.Tensor, footprint: torch.Tensor,
             base: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """What M_synth takes (Eq. 9): Psi(I_obj, I_back) or the inpainting of ``image`` where the objects
        were (``footprint`` (B, 1, H, W), their summed masks there); and that inpainting (None for psi),
        which ``base`` hands in when it is already known."""
        if self.psi is not None:
            return torch.sigmoid(self.psi(torch.cat([i_obj, i_back], 1))), None
        if base is None:
            base = inpaint_around(image, footprint, self.cfg.inpaint_radius)
        return base, base

    def _input_masks(self, image: torch.Tensor, seg_boxes: torch.Tensor, seg_masks: torch.Tensor, v: torch.Tensor
                     ) -> torch.Tensor:
        """M_seg (B, N, 1, H, W): the input masks pasted at their boxes (and with the warp appearance, their
        edges as mask_edges says); ``v`` (B, N, 1, 1, 1) 1 for a valid slot, else 0."""
        b, n = seg_boxes.shape[:2]
        h, w = image.shape[-2:]
        m_seg = paste(seg_masks.flatten(0, 1)[:, None], seg_boxes.flatten(0, 1), (h, w)).view(b, n, 1, h, w) * v
        if not self.warps:
            return m_seg
        if self.cfg.mask_edges == "guided":
            gray = image.float().mean(1, keepdim=True)
            m_seg = guided_filter(gray, m_seg[:, :, 0], self.cfg.guided_radius, self.cfg.guided_eps)[:, :, None] * v
        return m_seg

    def forward(self, image: torch.Tensor, seg_boxes: torch.Tensor, seg_masks: torch.Tensor,
                dyn_boxes: torch.Tensor, dyn_feats: torch.Tensor, dyn_masks: torch.Tensor,
                valid: torch.Tensor, held: torch.Tensor | None = None, source: dict[str, Any] | None = None
                ) -> dict[str, Any]:
        """image I^t (B, 3, H, W); boxes (B, N, 4) normalised cxcywh; masks (B, N, P, P); feats (B, N, C, P, P);
        ``seg_masks`` at any resolution (generator.mask_size).

        Returns every part of Eqs. 4-9: ``I_hat``, ``I_un``, ``I_obj``, ``I_back``, ``I_synth``,
        ``M_back``, ``M_synth``, ``M_dyn`` (B, N, 1, H, W), ``M_seg``.

        With the ``warp`` appearance each object and its mask move from x_seg to x_dyn by one
        resampling of ``image`` (plus F's correction), M_synth is what the objects leave that
        no object covers, M_seg - M_dyn, and I_un = I + sum_i w_i (O_i - I) + M_synth (fill - I),
        Eqs. 5-9 rearranged so that unmoved objects give back I exactly. ``held`` (B, N) bool
        (model.hold_below; warp only): entities whose boxes stay, drawn without F's correction and, where the
        refiner leaves the background alone (refine_background false), left alone by it too, so their pixels
        are the frame's own bit for bit, but where an object that moves uncovers them (M_synth, filled).
        ``source``: the output of a call with the same ``image``, ``seg_boxes``, ``seg_masks`` and ``valid``
        (a rollout that draws every step from the input frame), whose M_seg and inpainting (``I_inpaint``)
        depend on nothing else and are taken as they are.
        """
        b, n = dyn_boxes.shape[:2]
        h, w = image.shape[-2:]
        p = dyn_feats.shape[-1]
        v = valid.float()[:, :, None, None, None]
        m_seg = source["M_seg"] if source is not None else self._input_masks(image, seg_boxes, seg_masks, v)
        if self.warps:
            # Warp, F and paste for the valid slots only (an empty one weighs nothing: v = 0), which are
            # half to two thirds of them in a block-stack clip.
            rows = valid.flatten().nonzero().flatten()
            frame = image.float()[:, None].expand(-1, n, -1, -1, -1)
            layers = torch.cat([frame, m_seg], 2).flatten(0, 1)  # (B*N, 4, H, W)

            def move(x: torch.Tensor, fb: torch.Tensor, tb: torch.Tensor) -> torch.Tensor:
                return warp(x[None], fb[None], tb[None])[0]  # one resampling of both

            moved = on_rows(move, rows, layers, seg_boxes.flatten(0, 1), dyn_boxes.flatten(0, 1)).view(b, n, 4, h, w)
            obj = moved[:, :, :3]
            if self.cfg.correct:
                def correct(f: torch.Tensor, pixels: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
                    return paste(self.to_pixels.correction(f, pixels), box, (h, w))

                correction = on_rows(correct, rows, dyn_feats.flatten(0, 1), crop(image, seg_boxes, p).float(),
                                     dyn_boxes.flatten(0, 1)).view(b, n, 3, h, w)
                if held is not None:
                    correction = torch.where(held[:, :, None, None, None], torch.zeros_like(correction), correction)
                obj = obj + correction
            m_dyn = moved[:, :, 3:] * v
        else:
            m_dyn = paste(dyn_masks.flatten(0, 1)[:, None], dyn_boxes.flatten(0, 1), (h, w)).view(b, n, 1, h, w) * v
            rgb = self.to_pixels(dyn_feats.flatten(0, 1))  # F(f_dyn), (B*N, 3, P, P)
            obj = paste(rgb, dyn_boxes.flatten(0, 1), (h, w)).view(b, n, 3, h, w)
        weight = _normalise(m_dyn)
        i_obj = (weight * obj).sum(1)  # Eq. 5
        m_dyn_sum = weight.sum(1)
        m_seg_sum = _normalise(m_seg).sum(1)
        if self.warps:
            m_synth = (m_seg_sum - m_dyn_sum).clamp(0, 1)
            m_back = 1 - m_dyn_sum - m_synth
        else:
            m_back = (1 - m_seg_sum - m_dyn_sum).clamp(0, 1)  # Eq. 6
            m_synth = (1 - m_back - m_dyn_sum).clamp(0, 1)  # Eq. 8
        i_back = m_back * image  # Eq. 7
        fill, inpainted = self.fill(image, i_obj, i_back, m_seg_sum,
                                    None if source is None else source["I_inpaint"])
        i_synth = m_synth * fill  # Eq. 9
        if self.warps:
            i_un = image + (weight * (obj - image[:, None])).sum(1) + m_synth * (fill - image)
        else:
            i_un = i_back + i_obj + i_synth
        if self.refiner is None:
            i_hat = i_un
        elif self.cfg.refine_background:
            i_hat = (i_un + self.refiner(i_un)).clamp(0, 1)
        else:
            region = 1 - m_back
            if held is not None and self.warps:  # a held object is copied, as the background is
                region = (weight * (~held).float()[:, :, None, None, None]).sum(1) + m_synth
            i_hat = (i_un + region * self.refiner(i_un)).clamp(0, 1)
        return {"I_hat": i_hat, "I_un": i_un, "I_obj": i_obj, "I_back": i_back, "I_synth": i_synth,
                "M_back": m_back, "M_synth": m_synth, "M_dyn": m_dyn, "M_dyn_weighted": weight, "M_seg": m_seg,
                "I_inpaint": inpainted}
