"""The dynamics model D (paper, section "Dynamics Prediction", Eq. 1).

    x_dyn^{t+1}, p_dyn^{t+1} = D(x_seg^t, p_seg^t)

Each entity's box x and patch p = (f, m) (RoIAlign features, 256 x 14 x 14,
and mask, 1 x 14 x 14) are encoded to a latent; a fully connected network
maps it to the next latent; decoders give the next box and a residual update
of the patch. Entities are independent (as the authors', ``interaction: none``),
or see each other: ``attention`` passes messages between entities over
``interaction_layers`` layers, each message computed from both entities' states
and their relative geometry (centre offset, sizes; SlotFormer's attention over
slots), so a block can see what it rests on and what rests on it. With
``velocity`` the state also carries each entity's last centre motion
(x^t - x^{t-1}, zero at the input frame), a second-order D; with ``inertia``
D's box output is a change of that motion rather than of the position.

Boxes are ``(cx, cy, w, h)`` normalised by the image size, so one model
serves any resolution.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from opa.model.boxes import on_rows
from opa.model.boxes import cxcywh_to_xyxy, xyxy_to_cxcywh  # noqa: F401  (re-exported: D's callers convert with them)
from opa.config import option


@dataclass
class DynamicsConfig:
    feature_channels: int = option(256, "RoIAlign feature channels of a patch (Mask R-CNN: 256)")
    patch_size: int = option(14, "patch resolution (the paper's patch size 14)")
    latent: int = option(64, "latent size per entity (the authors: 64)")
    hidden: int = option(64, "width of the fully connected network")
    layers: int = option(4, "hidden layers of the fully connected network (the paper: 4)")
    width: int = option(128, "channels of the patch encoder's and decoder's convolutions (the authors: 128)")
    reduce: int = option(
        0, "a 1 x 1 convolution first takes the 257-channel patch to this many channels, and the decoder ends with "
        "one back from them (0: none, the authors'): the 3 x 3 convolutions on 257 channels are most of D's cost, "
        "which bounds the dynamics stage's steps on a CPU (bench/train_step.py)")
    resize: bool = option(False, "let box width/height change (the authors kept them fixed)")
    interaction: Literal["none", "attention"] = option(
        "none", "none: entities independent (the paper); attention: multi-head attention between entities whose "
        "keys and values see the pair's relative geometry")
    interaction_layers: int = option(2, "attention: message-passing layers")
    heads: int = option(4, "attention: heads (hidden must divide by it)")
    inputs: Literal["features+mask", "mask"] = option(
        "features+mask", "what D's encoder reads of a patch: the RoIAlign features and the mask (the paper), or "
        "the mask alone, so that where a block goes is read from shapes and geometry, never from its texture or "
        "lighting: a look training never saw then changes nothing D sees but the masks")
    features: Literal["predict", "carry"] = option(
        "predict", "the patch features f: predict = D decodes their change (the paper, p_dyn = (f, m)); carry = "
        "each entity keeps its input frame's features and D decodes the mask's change alone. With the warp "
        "appearance G draws an object from the frame's own pixels and the features only feed F's small "
        "correction, while decoding 256 x 14 x 14 features is most of a dynamics-stage step's cost "
        "(bench/train_step.py)")
    velocity: bool = option(
        False, "feed D each entity's last predicted centre motion (zero at the first step), so that it can "
        "accelerate: a block falling from rest moves 1 : 3 : 5 over three steps, and a D that sees only the box "
        "and patch tends to one speed, too fast at the first step and too slow at the last")
    inertia: bool = option(
        False, "with velocity: an entity keeps its last centre motion unless D says otherwise (next centre = centre "
        "+ last motion + D's output), so an untrained D extrapolates the observed motion rather than holding "
        "still; the function D can express is the same, only where its training starts differs")

    @property
    def reads_features(self) -> bool:
        """Whether D reads or changes the patch features at all (not when it reads masks and carries them)."""
        return self.inputs != "mask" or self.features != "carry"


class PatchEncoder(nn.Module):
    """257 x 14 x 14 patch -> latent (the authors' conv/pool stack, optionally after a 1 x 1 reduction)."""

    def __init__(self, in_ch: int, latent: int, width: int = 128, reduce: int = 0):
        super().__init__()
        head: list[nn.Module] = [nn.Conv2d(in_ch, reduce, 1), nn.ReLU()] if reduce else []
        self.net = nn.Sequential(
            *head,
            nn.Conv2d(reduce or in_ch, width, 3, padding=1), nn.ReLU(), nn.MaxPool2d(3, 2),
            nn.Conv2d(width, width, 3, padding=1), nn.ReLU(), nn.MaxPool2d(3, 2),
            nn.Conv2d(width, latent, 3, padding=1), nn.AdaptiveAvgPool2d(1),
        )

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        return self.net(p).flatten(1)


class PatchDecoder(nn.Module):
    """Latent -> patch update: transposed convs 1 -> 4 -> 7 -> 14 (then a 1 x 1 expansion back to the patch's
    channels when ``reduce``); last layer zero so D starts as identity."""

    def __init__(self, latent: int, out_ch: int, patch_size: int, width: int = 128, reduce: int = 0):
        super().__init__()
        self.patch_size = patch_size
        tail: list[nn.Module] = [nn.ReLU(), nn.Conv2d(reduce, out_ch, 1)] if reduce else []
        self.net = nn.Sequential(
            nn.ConvTranspose2d(latent, width, 4), nn.ReLU(),  # 1 -> 4
            nn.ConvTranspose2d(width, width, 3, stride=2, padding=1), nn.ReLU(),  # 4 -> 7
            nn.ConvTranspose2d(width, reduce or out_ch, 4, stride=2, padding=1),  # 7 -> 14
            *tail,
        )
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        out = self.net(z[:, :, None, None])
        if out.shape[-1] != self.patch_size:
            out = nn.functional.interpolate(out, size=self.patch_size, mode="bilinear", align_corners=False)
        return out


def pair_geometry(boxes: torch.Tensor, velocity: torch.Tensor | None = None) -> torch.Tensor:
    """Relative geometry of every ordered pair (i, j) of entities: (B, N, N, 6 or 8).

    The offset of j's centre from i's, both sizes, and with ``velocity`` j's motion relative
    to i's; scaled by 5 so that neighbouring blocks (~0.1 of the image apart) give inputs ~0.5.
    """
    c, wh = boxes[..., :2], boxes[..., 2:]
    n = boxes.shape[1]
    parts = [c[:, None] - c[:, :, None], wh[:, :, None].expand(-1, -1, n, -1), wh[:, None].expand(-1, n, -1, -1)]
    if velocity is not None:
        parts.append(2 * (velocity[:, None] - velocity[:, :, None]))  # x 5 x 2: motions are ~0.01-0.05
    return 5 * torch.cat(parts, -1)


class Relational(nn.Module):
    """Message passing between the entities of an image (the ``attention`` interaction).

    Layer l updates every entity's state h_i from messages of the other valid entities j:
    h_i += sum_j softmax_j(q_i . k_ij) v_ij with k_ij, v_ij = W [h_j, g_ij], followed by a
    residual MLP. g_ij is :func:`pair_geometry`. An entity alone in its image gets no message.
    """

    def __init__(self, width: int, geometry: int, layers: int, heads: int):
        super().__init__()
        if width % heads:
            raise ValueError(f"dynamics.hidden {width} must be a multiple of dynamics.heads {heads}")
        self.heads = heads
        self.norms = nn.ModuleList(nn.LayerNorm(width) for _ in range(layers))
        self.q = nn.ModuleList(nn.Linear(width, width) for _ in range(layers))
        self.kv = nn.ModuleList(nn.Linear(width + geometry, 2 * width) for _ in range(layers))
        self.o = nn.ModuleList(nn.Linear(width, width) for _ in range(layers))
        self.ffn = nn.ModuleList(nn.Sequential(nn.LayerNorm(width), nn.Linear(width, 2 * width), nn.ReLU(),
                                               nn.Linear(2 * width, width)) for _ in range(layers))

    def forward(self, h: torch.Tensor, geometry: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """h (B, N, W) entity states, geometry (B, N, N, G) of pairs (i, j), valid (B, N) -> new states."""
        b, n, w = h.shape
        # Pair (i, j) carries a message when j is valid and j != i.
        link = valid[:, None, :] & ~torch.eye(n, dtype=torch.bool, device=h.device)[None]
        anyone = link.any(-1, keepdim=True)  # (B, N, 1)
        for l, norm in enumerate(self.norms):
            x = norm(h)
            xj = x[:, None].expand(-1, n, -1, -1)  # (B, N_i, N_j, W)
            d = w // self.heads
            q = self.q[l](x).view(b, n, 1, self.heads, d)
            k, v = self.kv[l](torch.cat([xj, geometry], -1)).view(b, n, n, 2, self.heads, d).unbind(3)
            logits = (q * k).sum(-1) / d ** 0.5  # (B, N_i, N_j, heads)
            # A finite fill, then zeroed: a row with no link gets no message and no NaN.
            logits = logits.masked_fill(~link[..., None], -1e4)
            att = torch.softmax(logits, 2) * link[..., None]
            msg = self.o[l]((att[..., None] * v).sum(2).reshape(b, n, w))
            h = h + msg * anyone
            h = h + self.ffn[l](h)
        return h


class Dynamics(nn.Module):
    """D: (box, patch) of N entities at t -> (box, patch) at t+1 (Eq. 1)."""

    def __init__(self, cfg: DynamicsConfig):
        super().__init__()
        self.cfg = cfg
        ch = cfg.feature_channels + 1  # features and mask
        self.encoder = PatchEncoder(ch if cfg.inputs == "features+mask" else 1, cfg.latent, cfg.width, cfg.reduce)
        if cfg.inertia and not cfg.velocity:
            raise ValueError("dynamics.inertia needs dynamics.velocity: true (it carries the last motion D is fed)")
        inp = cfg.latent + 4 + (2 if cfg.velocity else 0)
        layers: list[nn.Module] = [nn.Linear(inp, cfg.hidden), nn.ReLU()]
        for _ in range(cfg.layers):
            layers += [nn.Linear(cfg.hidden, cfg.hidden), nn.ReLU()]
        self.mlp = nn.Sequential(*layers)
        self.relational = (Relational(cfg.hidden, 8 if cfg.velocity else 6, cfg.interaction_layers, cfg.heads)
                           if cfg.interaction == "attention" else None)
        self.to_latent = nn.Linear(cfg.hidden, cfg.latent)
        self.to_box = nn.Linear(cfg.hidden, 4)
        nn.init.zeros_(self.to_box.weight)  # start from "nothing moves"
        nn.init.zeros_(self.to_box.bias)
        if cfg.features not in ("predict", "carry"):
            raise ValueError(f"dynamics.features must be predict or carry, got {cfg.features!r}")
        self.decoder = PatchDecoder(cfg.latent, ch if cfg.features == "predict" else 1, cfg.patch_size, cfg.width,
                                    cfg.reduce if cfg.features == "predict" else 0)
        # An ablation, not a config: boxes held where they are (``opa evaluate --baselines static``
        # asks whether D's motion is worth anything beyond what G does with the objects in place).
        self.hold_boxes = False

    def forward(self, boxes: torch.Tensor, feats: torch.Tensor, masks: torch.Tensor,
                valid: torch.Tensor | None = None, velocity: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step (Eq. 1).

        boxes (B, N, 4) normalised cxcywh; feats (B, N, C, P, P); masks (B, N, P, P) probabilities;
        valid (B, N) bool; velocity (B, N, 2) the centres' last motion (read only with
        ``cfg.velocity``; None: at rest). Returns next boxes, features and masks (mask in [0, 1]).
        """
        b, n = boxes.shape[:2]
        p = self.cfg.patch_size
        seen = [feats, masks[:, :, None]] if self.cfg.inputs == "features+mask" else [masks[:, :, None]]
        patch = torch.cat(seen, 2).flatten(0, 1)  # (B*N, C+1 or 1, P, P)
        alive = valid if valid is not None else torch.ones(b, n, dtype=torch.bool, device=boxes.device)
        # The patch convolutions (most of D's time) see the valid slots only: an empty slot's output is
        # its input (below) and no valid entity reads its latent, and 30-50% of the slots of a block-stack
        # clip are empty (bench/train_step.py).
        rows = alive.flatten().nonzero().flatten()
        z = on_rows(self.encoder, rows, patch).view(b, n, -1)
        inputs = [z, boxes]
        v = None
        if self.cfg.velocity:
            v = boxes.new_zeros(b, n, 2) if velocity is None else velocity.to(boxes.dtype)
        if v is not None:
            # x10: a step's motion is ~0.01-0.05 of the image, the other inputs are ~0.1-1.
            inputs.append(10 * v)
        h = self.mlp(torch.cat(inputs, -1))
        if self.relational is not None:
            h = self.relational(h, pair_geometry(boxes, v).to(h.dtype), alive)
        dbox = self.to_box(h)
        if self.cfg.inertia:
            dbox = torch.cat([dbox[..., :2] + v, dbox[..., 2:]], -1)
        if self.hold_boxes:
            dbox = torch.zeros_like(dbox)
        if self.cfg.resize:
            wh = boxes[..., 2:] * torch.exp(dbox[..., 2:].clamp(-2, 2))
        else:
            wh = boxes[..., 2:]
        next_boxes = torch.cat([boxes[..., :2] + dbox[..., :2], wh], -1)
        dpatch = on_rows(self.decoder, rows, self.to_latent(h).flatten(0, 1)).view(b, n, -1, p, p)
        next_feats = feats + dpatch[:, :, :-1] if self.cfg.features == "predict" else feats
        # The mask is updated in logit space so it stays a probability.
        logit = torch.logit(masks.clamp(1e-4, 1 - 1e-4))
        next_masks = torch.sigmoid(logit + dpatch[:, :, -1])
        if valid is not None:
            keep = valid[..., None]
            next_boxes = torch.where(keep, next_boxes, boxes)
            if self.cfg.features == "predict":
                next_feats = torch.where(keep[..., None, None], next_feats, feats)
            next_masks = torch.where(keep[..., None], next_masks, masks)
        return next_boxes, next_feats, next_masks
