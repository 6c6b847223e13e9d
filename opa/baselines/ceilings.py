"""Ceilings: the best that moving each object's pixels can do, computed from the future's ground truth.

Not predictors: they read the true future. In the same ``opa evaluate`` table as the models
(``--baselines copy-last,gt-shift,gt-shift-inpaint,gt-shift-fill``) they say how much of copy-last's error an
object-centric predictor of OPA's kind (paste the input's object pixels at new boxes, Eq. 5;
copy the background, Eq. 7; synthesise what was uncovered, Eq. 9) could remove on a data set:

- ``gt-shift``: the input frame I^t with each visible object's pixels (its true mask at t) moved
  by the true displacement of its centre to frame t+k, drawn only where the object truly is at
  t+k (so what hides it then hides it here: the truth's depth order). Perfect dynamics D for
  translation, nothing synthesised: where an object left, I^t stays (Psi never paints).
- ``gt-shift-fill``: ``gt-shift``, and the pixels an object uncovered (under some object's true
  mask at t and no object's at t+k) taken from the true frame t+k: perfect D and a perfect Psi.
- ``gt-shift-inpaint``: ``gt-shift``, the uncovered pixels filled as OPA's G fills them
  (``generator.fill: inpaint``: OpenCV's inpainting of I^t with every object's true mask at t, a
  pixel wider, removed): perfect D and masks with G's own fill, so the gap from it to
  ``gt-shift-fill`` is what the fill costs, and the gap from OPA to it what D and the masks cost.

What none of them can do is what a translated patch cannot show: rotation, the shading that changes
with it, shadows that move with the object. Where ``gt-shift`` is near copy-last, those are
where the error lies, and a model that only moves pixels cannot get far below copy-last there.
"""
from __future__ import annotations

from typing import Any, Literal

import torch
import torch.nn.functional as F

from opa.model.generator import GeneratorConfig, inpaint_around


def _translate(x: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) maps moved by ``shift`` (B, 2) pixels (dx, dy), bilinear, zeros shifted in."""
    b, _, h, w = x.shape
    theta = torch.zeros(b, 2, 3, dtype=x.dtype, device=x.device)
    theta[:, 0, 0] = 1
    theta[:, 1, 1] = 1
    # Output pixel u samples the input at u - shift; normalised coordinates span 2 over the image.
    theta[:, 0, 2] = -2 * shift[:, 0] / w
    theta[:, 1, 2] = -2 * shift[:, 1] / h
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


Fill = Literal["none", "truth", "inpaint"]
NAMES: dict[str, Fill] = {"gt-shift": "none", "gt-shift-fill": "truth", "gt-shift-inpaint": "inpaint"}


class GroundTruthShift:
    """``gt-shift`` (``fill="none"``), ``gt-shift-fill`` (``"truth"``) and ``gt-shift-inpaint`` (``"inpaint"``):
    see the module docstring.

    ``rollout(image, steps, gt)`` needs the clip's ground truth with ``masks`` and, under
    ``"future"``, the true frames (B, K, 3, H, W) that ``opa evaluate`` passes to a model
    whose ``needs_future`` is set.
    """

    needs_gt = True
    needs_masks = True
    needs_future = True

    def __init__(self, fill: Fill = "none"):
        if fill not in NAMES.values():
            raise ValueError(f"unknown fill {fill!r}; use one of {', '.join(NAMES.values())}")
        self.fill = fill
        self.method = next(name for name, f in NAMES.items() if f == fill)

    def rollout(self, image: torch.Tensor, steps: int, gt: dict[str, Any] | None = None
                ) -> list[dict[str, Any]]:
        if gt is None or "masks" not in gt or (self.fill == "truth" and "future" not in gt):
            raise ValueError(f"{self.method} needs the ground-truth masks"
                             + (" and the true future frames" if self.fill == "truth" else ""))
        masks, centers = gt["masks"].float(), gt["centers"].float()
        present = gt["visible"] & gt["valid"][:, None]
        image = image.float()
        was = (masks[:, 0] * present[:, 0, :, None, None]).amax(1, keepdim=True) > 0.5
        # G's own fill (generator.fill: inpaint, its default radius) around the objects' true masks
        filled = inpaint_around(image, was.float(), GeneratorConfig().inpaint_radius) if self.fill == "inpaint" else None
        outs = []
        for k in range(steps):
            t = k + 1  # clip frame 0 is the input (context 1)
            pred = image.clone()
            for o in range(masks.shape[2]):
                move = present[:, 0, o] & present[:, t, o]
                if not bool(move.any()):
                    continue
                shift = torch.where(move[:, None], centers[:, t, o] - centers[:, 0, o], torch.zeros_like(centers[:, 0, o]))
                m = _translate(masks[:, 0, o, None], shift) * masks[:, t, o, None] * move.float()[:, None, None, None]
                pred = (1 - m) * pred + m * _translate(image, shift)
            if self.fill != "none":
                now = (masks[:, t] * present[:, t, :, None, None]).amax(1, keepdim=True) > 0.5
                uncovered = (was & ~now).float()
                source = gt["future"][:, k].float() if filled is None else filled
                pred = (1 - uncovered) * pred + uncovered * source
            outs.append({"I_hat": pred})
        return outs


CEILINGS = {name: (lambda fill=fill: GroundTruthShift(fill)) for name, fill in NAMES.items()}
