"""Augmented segmenter training frames: geometry (mirror, zoom) moves with the frame, colours change alone."""
from __future__ import annotations

import pytest
import torch

from opa.data.augment import AugmentConfig, Augmented


class _Frames(torch.utils.data.Dataset):
    """One frame with a red square at a known place, its box and mask."""

    def __len__(self) -> int:
        return 1

    def __getitem__(self, i):
        image = torch.full((3, 32, 32), 0.5)
        image[:, 4:12, 2:10] = torch.tensor([0.9, 0.1, 0.1])[:, None, None]
        masks = torch.zeros(1, 32, 32, dtype=torch.uint8)
        masks[0, 4:12, 2:10] = 1
        return image, {"boxes": torch.tensor([[2.0, 4.0, 10.0, 12.0]]), "masks": masks, "image_id": torch.tensor(7)}


def test_a_mirrored_frame_takes_its_boxes_and_masks_with_it():
    image, target = Augmented(_Frames(), AugmentConfig(flip=1.0))[0]
    assert torch.equal(target["boxes"], torch.tensor([[22.0, 4.0, 30.0, 12.0]]))
    assert torch.equal(target["masks"][0, 4:12, 22:30], torch.ones(8, 8, dtype=torch.uint8))
    assert int(target["masks"].sum()) == 64 and int(target["image_id"]) == 7
    # The square's pixels moved with its mask.
    assert torch.allclose(image[:, 4:12, 22:30], torch.tensor([0.9, 0.1, 0.1])[:, None, None].expand(3, 8, 8))


def test_colour_jitter_changes_the_pixels_and_nothing_else():
    frames = _Frames()
    image0, target0 = frames[0]
    torch.manual_seed(0)
    image, target = Augmented(frames, AugmentConfig(brightness=0.4, contrast=0.4, saturation=0.4, hue=0.1))[0]
    assert not torch.allclose(image, image0) and 0 <= float(image.min()) and float(image.max()) <= 1
    assert torch.equal(target["boxes"], target0["boxes"]) and torch.equal(target["masks"], target0["masks"])


def test_a_zoomed_frame_scales_its_box_and_mask_about_the_centre_and_fills_the_border():
    frames = _Frames()
    torch.manual_seed(0)
    seen = set()
    for _ in range(20):
        image, target = Augmented(frames, AugmentConfig(scale=0.5))[0]
        assert image.shape == (3, 32, 32) and int(target["image_id"]) == 7
        if len(target["boxes"]) == 0:
            seen.add("dropped")
            continue
        # The box still encloses its mask, and both moved as a zoom about the centre (16, 16) moves them.
        rows, cols = target["masks"][0].nonzero(as_tuple=True)
        x0, y0, x1, y1 = target["boxes"][0].tolist()
        assert x0 - 1 <= float(cols.min()) and float(cols.max()) + 1 <= x1 + 1
        assert y0 - 1 <= float(rows.min()) and float(rows.max()) + 1 <= y1 + 1
        factor = (y1 - y0) / 8
        assert abs((y0 + y1) / 2 - (16 + (8 - 16) * factor)) < 1
        seen.add("in" if factor > 1 else "out")
        # The uncovered border is the frame's mean colour, not black.
        if factor < 0.9:
            assert float(image[:, 0, -1].min()) > 0.3
    assert {"in", "out"} <= seen


def test_an_object_zoomed_out_of_the_frame_is_dropped_with_its_mask():
    class Corner(_Frames):
        def __getitem__(self, i):
            image, _ = super().__getitem__(i)
            masks = torch.zeros(1, 32, 32, dtype=torch.uint8)
            masks[0, 0:2, 0:2] = 1
            return image, {"boxes": torch.tensor([[0.0, 0.0, 2.0, 2.0]]), "masks": masks, "image_id": torch.tensor(7)}

    torch.manual_seed(0)
    counts = [len(Augmented(Corner(), AugmentConfig(scale=0.9))[0][1]["boxes"]) for _ in range(20)]
    dropped = [i for i, c in enumerate(counts) if c == 0]
    assert dropped and len(dropped) < 20


def test_bad_augment_settings_are_refused():
    with pytest.raises(ValueError, match="flip"):
        AugmentConfig(flip=1.5)
    with pytest.raises(ValueError, match="scale"):
        AugmentConfig(scale=1.0)
    with pytest.raises(ValueError, match="hue"):
        AugmentConfig(hue=0.7)
    assert not AugmentConfig().active and AugmentConfig(hue=0.1).active and AugmentConfig(scale=0.1).active
