"""Augmented segmenter training frames: geometry moves with the frame, colours change alone, runs repeat."""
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


def test_bad_augment_settings_are_refused():
    with pytest.raises(ValueError, match="flip"):
        AugmentConfig(flip=1.5)
    with pytest.raises(ValueError, match="hue"):
        AugmentConfig(hue=0.7)
    assert not AugmentConfig().active and AugmentConfig(hue=0.1).active
