"""The sharpness ratio: gradient energy inside the moved objects' boxes, prediction over truth."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from opa.evaluation import objects as P


def _falling_square():
    """A checkered 8 px square falling 4 px a frame on a flat background, with its ground truth."""
    s, steps = 32, 2
    frames, boxes = [], []
    for t in range(steps + 1):
        f = torch.full((3, s, s), 0.4)
        y0 = 4 + 4 * t
        f[:, y0:y0 + 8, 12:20] = (torch.arange(8)[:, None] + torch.arange(8)[None]) % 2 * 0.8 + 0.1
        frames.append(f)
        boxes.append([12.0, y0, 20.0, y0 + 8.0])
    gt = {"boxes": torch.tensor(boxes)[None, :, None], "visible": torch.ones(1, steps + 1, 1, dtype=torch.bool),
          "valid": torch.ones(1, 1, dtype=torch.bool)}
    return torch.stack(frames)[None], gt


def test_the_truth_scores_one_a_blur_less_and_a_still_object_is_not_counted():
    frames, gt = _falling_square()
    truth = frames[:, 1:]
    region = P.moved_regions(gt, 1, 2, 32)
    # The boxes where the square was and where it is, and nothing else.
    assert region[0, 0, 4:16, 12:20].all() and region[0, 0].sum() == 12 * 8
    e_truth = P.gradient_energy(truth, region)
    blurred = F.avg_pool2d(truth.flatten(0, 1), 3, stride=1, padding=1).view_as(truth)
    same = P.sharpness_summary([e_truth], [e_truth])
    blur = P.sharpness_summary([P.gradient_energy(blurred, region)], [e_truth])
    assert same["per_step"] == [1.0, 1.0] and same["mean"] == 1.0 and same["clips"] == 1
    assert all(r < 0.5 for r in blur["per_step"])
    still = {**gt, "boxes": gt["boxes"][:, :1].expand(-1, 3, -1, -1)}
    assert not P.moved_regions(still, 1, 2, 32).any()
