"""A SimVP-style pixel predictor (Gao et al., CVPR 2022, "SimVP: Simpler yet Better Video Prediction").

The plain modern video predictor a user would try instead of an object-centric model: no objects, no
recurrence, only convolutions. Written here after the paper's description (no code copied):

- a spatial encoder E, applied to each of the C context frames I^{t-C+1..t} alone: ``spatial_layers``
  3x3 conv + GroupNorm + LeakyReLU blocks, every second one of stride 2, to ``spatial`` channels at
  S / 2^(spatial_layers // 2);
- a translator T over the time axis: the C frames' codes stacked along channels (C * ``spatial``)
  pass a U-shaped stack of inception blocks (a 1x1 conv, then parallel group convolutions of
  ``kernels`` sizes, summed; ``translator_layers`` down and as many up, with skips), which maps them
  to the codes of the K predicted frames (K * ``spatial`` channels);
- a spatial decoder D, applied to each predicted frame's code: the encoder mirrored (transposed
  convs where it strode), its last block also given the first encoder block's features of the last
  input frame (the paper's skip from E to D), then a 1x1 readout to RGB.

Two departures, both to fit the comparison with OPA: the readout is a correction added to the last
input frame, I_hat^{t+k} = clamp(I^t + D_k, 0, 1), with the readout zero-initialised, so an untrained
model predicts copy-last exactly (the baseline every model here is scored against) and training starts
from it; and the model predicts K = ``clips.horizon`` frames from C = ``clips.context`` frames as OPA
does, continuing recursively (its last C frames, predicted ones included, as the next input) when asked
for more steps than K. Loss: L_pred = mean_k ||I_hat^{t+k} - I^{t+k}||^2, the pixel term of OPA's Eq. 10.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from opa.config import option


@dataclass
class SimVPConfig:
    spatial: int = option(16, "channels of the spatial encoder and decoder (the paper's hid_S)")
    temporal: int = option(64, "channels inside the translator (the paper's hid_T)")
    spatial_layers: int = option(4, "conv blocks of the encoder and of the decoder, every second one striding 2 "
                                    "(the paper's N_S)")
    translator_layers: int = option(3, "inception blocks on the translator's way down, as many back up "
                                       "(the paper's N_T)")
    kernels: tuple[int, ...] = option((3, 5, 7, 11), "kernel sizes of an inception block's parallel group convolutions")
    groups: int = option(4, "groups of those convolutions (lowered to a divisor of the channels where needed)")
    lr: float = option(1e-3, "Adam learning rate")

    def __post_init__(self) -> None:
        if min(self.spatial, self.temporal, self.spatial_layers, self.translator_layers, self.groups) < 1:
            raise ValueError("simvp: spatial, temporal, spatial_layers, translator_layers and groups must be >= 1")
        if not self.kernels or any(k < 1 or k % 2 == 0 for k in self.kernels):
            raise ValueError(f"simvp.kernels must be odd sizes, got {self.kernels}")


def _norm_act(channels: int) -> list[nn.Module]:
    return [nn.GroupNorm(math.gcd(2, channels), channels), nn.LeakyReLU(0.2)]


def _conv_block(cin: int, cout: int, stride: int) -> nn.Module:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1), *_norm_act(cout))


def _up_block(cin: int, cout: int, stride: int) -> nn.Module:
    if stride == 1:
        return _conv_block(cin, cout, 1)
    # k 4, stride 2, padding 1: exactly twice the size, undoing the encoder's stride-2 block.
    return nn.Sequential(nn.ConvTranspose2d(cin, cout, 4, stride=2, padding=1), *_norm_act(cout))


class Inception(nn.Module):
    """1x1 conv to ``cmid`` channels, then group convolutions of several kernel sizes side by side, summed."""

    def __init__(self, cin: int, cmid: int, cout: int, kernels: list[int], groups: int):
        super().__init__()
        self.reduce = nn.Conv2d(cin, cmid, 1)
        g = math.gcd(groups, math.gcd(cmid, cout))  # a group convolution needs both counts divisible
        self.branches = nn.ModuleList(
            nn.Sequential(nn.Conv2d(cmid, cout, k, padding=k // 2, groups=g), nn.GroupNorm(g, cout),
                          nn.LeakyReLU(0.2)) for k in kernels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.reduce(x)
        return sum(branch(x) for branch in self.branches)  # type: ignore[return-value]


class Translator(nn.Module):
    """(B, cin, h, w) -> (B, cout, h, w): inception blocks down, then up with the skips of the way down."""

    def __init__(self, cin: int, hidden: int, cout: int, layers: int, kernels: list[int], groups: int):
        super().__init__()
        mid = max(1, hidden // 2)
        self.down = nn.ModuleList(
            [Inception(cin if i == 0 else hidden, mid, hidden, kernels, groups) for i in range(layers)])
        ups = []
        for i in range(layers):
            last = i == layers - 1
            ups.append(Inception(hidden if i == 0 else 2 * hidden, mid, cout if last else hidden, kernels, groups))
        self.up = nn.ModuleList(ups)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for block in self.down:
            x = block(x)
            skips.append(x)
        skips.pop()  # the deepest output is the way up's input, not a skip
        x = self.up[0](x)
        for block in self.up[1:]:
            x = block(torch.cat([x, skips.pop()], 1))
        return x


class SimVP(nn.Module):
    """C context frames -> K predicted frames, each a correction of the last input frame (module docstring)."""

    # Training and evaluation hand rollout() the context frames before the input frame (clips.context > 1).
    takes_history = True

    def __init__(self, cfg: SimVPConfig, image_size: int, context: int = 1, horizon: int = 3):
        super().__init__()
        self.down_factor = 2 ** (cfg.spatial_layers // 2)
        if image_size % self.down_factor:
            raise ValueError(f"simvp with {cfg.spatial_layers} spatial layers needs an image size divisible by "
                             f"{self.down_factor}, got {image_size}")
        if context < 1 or horizon < 1:
            raise ValueError(f"simvp needs context >= 1 and horizon >= 1, got {context}, {horizon}")
        self.cfg, self.image_size, self.context, self.horizon = cfg, image_size, context, horizon
        c = cfg.spatial
        strides = [2 if i % 2 else 1 for i in range(cfg.spatial_layers)]
        self.encoder = nn.ModuleList([_conv_block(3 if i == 0 else c, c, s) for i, s in enumerate(strides)])
        self.translator = Translator(context * c, cfg.temporal, horizon * c, cfg.translator_layers,
                                     list(cfg.kernels), cfg.groups)
        # The encoder mirrored; the last block (full resolution) also reads the first encoder block's output.
        rev = strides[::-1]
        self.decoder = nn.ModuleList([_up_block(2 * c if i == len(rev) - 1 else c, c, s) for i, s in enumerate(rev)])
        self.readout = nn.Conv2d(c, 3, 1)
        # Zero correction: untrained, every predicted frame is the last input frame, bit for bit.
        nn.init.zeros_(self.readout.weight)
        nn.init.zeros_(self.readout.bias)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, C, 3, S, S) context frames, oldest first -> (B, K, 3, S, S) the next K frames."""
        b, n, _, s, _ = frames.shape
        if n != self.context:
            raise ValueError(f"simvp was built for {self.context} context frames, got {n}")
        c, k = self.cfg.spatial, self.horizon
        h = frames.flatten(0, 1)
        skip = None
        for i, block in enumerate(self.encoder):
            h = block(h)
            if i == 0:
                skip = h
        assert skip is not None
        side = s // self.down_factor
        y = self.translator(h.reshape(b, n * c, side, side)).reshape(b * k, c, side, side)
        # The skip of the last input frame, the one the correction applies to, for each of the K frames.
        skip_last = skip.reshape(b, n, c, s, s)[:, -1]
        for i, block in enumerate(self.decoder):
            if i == len(self.decoder) - 1:
                y = torch.cat([y, skip_last[:, None].expand(b, k, c, s, s).reshape(b * k, c, s, s)], 1)
            y = block(y)
        delta = self.readout(y).reshape(b, k, 3, s, s)
        return (frames[:, -1:] + delta).clamp(0, 1)

    def context_frames(self, image: torch.Tensor, history: torch.Tensor | None) -> torch.Tensor:
        """(B, C, 3, S, S): ``history``'s last C-1 frames and ``image``.

        Fewer earlier frames than C-1 (none, as ``opa predict`` gives from one image) are filled
        with the oldest one there is: the scene as if it had stood still before.
        """
        frames = image[:, None]
        if history is not None and self.context > 1:
            frames = torch.cat([history[:, -(self.context - 1):], frames], 1)
        if frames.shape[1] < self.context:
            pad = frames[:, :1].expand(-1, self.context - frames.shape[1], -1, -1, -1)
            frames = torch.cat([pad, frames], 1)
        return frames

    def rollout(self, image: torch.Tensor, steps: int, gt: dict[str, torch.Tensor] | None = None,
                history: torch.Tensor | None = None) -> list[dict[str, Any]]:
        """``steps`` predicted frames from ``image`` (B, 3, S, S); each step's ``I_hat`` (B, 3, S, S).

        ``history`` (B, C'-1, 3, S, S): the frames before ``image``, oldest first (:meth:`context_frames`).
        Past K steps it predicts on from its last C frames, predicted ones included. ``gt`` is not read.
        """
        frames = self.context_frames(image, history)
        out: list[torch.Tensor] = []
        while len(out) < steps:
            pred = self(frames)
            out.extend(pred.unbind(1))
            frames = torch.cat([frames, pred], 1)[:, -self.context:]
        return [{"I_hat": f} for f in out[:steps]]

    def losses(self, frames: torch.Tensor, targets: Any = None, gt: dict[str, torch.Tensor] | None = None,
               context: int = 1) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
        """L = L_pred = mean_k ||I_hat^{t+k} - I^{t+k}||^2 over the clip's frames after its ``context`` frames."""
        history = frames[:, :context - 1] if context > 1 else None
        outs = self.rollout(frames[:, context - 1], frames.shape[1] - context, history=history)
        pred = torch.stack([o["I_hat"] for o in outs], 1) if outs else frames[:, context:]
        l_pred = F.mse_loss(pred, frames[:, context:])
        return {"L": l_pred, "L_pred": l_pred}, outs
