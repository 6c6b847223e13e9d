"""Mirror and photometric augmentation of the segmenter's training frames (beyond the paper).

The segmenter learns what an object is from one renderer's look; the videos it is judged on come
from others (other textures, lights, camera). Mirroring a frame left-right gives another physically
valid scene; jittering brightness, contrast, saturation and hue shows it the same objects under
other lights and surfaces, so that "object" is learnt from shape and boundaries more than from the
training look's colours. torchvision's ``transforms.v2`` moves the boxes and masks with the frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.utils.data import Dataset
from torchvision import tv_tensors
from torchvision.transforms import v2

from opa.config import option


@dataclass
class AugmentConfig:
    flip: float = option(0.0, "probability of mirroring a training frame left-right, its boxes and masks with it")
    brightness: float = option(0.0, "ColorJitter's brightness: each frame's brightness scaled by U(1 - b, 1 + b)")
    contrast: float = option(0.0, "ColorJitter's contrast, likewise")
    saturation: float = option(0.0, "ColorJitter's saturation, likewise")
    hue: float = option(0.0, "ColorJitter's hue: the hue shifted by U(-h, h) turns of the colour wheel (at most 0.5)")

    def __post_init__(self) -> None:
        if not 0 <= self.flip <= 1:
            raise ValueError(f"augment.flip is a probability, got {self.flip}")
        if min(self.brightness, self.contrast, self.saturation) < 0 or not 0 <= self.hue <= 0.5:
            raise ValueError(f"augment: brightness, contrast and saturation must be >= 0 and hue in [0, 0.5], got "
                             f"{self.brightness}, {self.contrast}, {self.saturation}, {self.hue}")

    @property
    def jitters(self) -> bool:
        return max(self.brightness, self.contrast, self.saturation, self.hue) > 0

    @property
    def active(self) -> bool:
        return self.flip > 0 or self.jitters


class Augmented(Dataset):
    """``dataset``'s ``(image (3, S, S) in [0, 1], target with boxes xyxy and masks)`` samples, augmented.

    The draws come from torch's global generator, which the training loop seeds (and, in data-loading
    workers, Lightning seeds per worker), so a run repeats.
    """

    def __init__(self, dataset: Dataset, cfg: AugmentConfig):
        self.dataset, self.cfg = dataset, cfg
        steps: list[v2.Transform] = []
        if cfg.flip > 0:
            steps.append(v2.RandomHorizontalFlip(cfg.flip))
        if cfg.jitters:
            steps.append(v2.ColorJitter(cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue))
        self.transform = v2.Compose(steps)

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, i: int) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        image, target = self.dataset[i]
        size = tuple(image.shape[-2:])
        boxes = tv_tensors.BoundingBoxes(target["boxes"], format="XYXY", canvas_size=size)
        masks = tv_tensors.Mask(target["masks"])
        image, boxes, masks = self.transform(tv_tensors.Image(image), boxes, masks)
        return image.as_subclass(torch.Tensor).clamp_(0, 1), {
            **target, "boxes": boxes.as_subclass(torch.Tensor), "masks": masks.as_subclass(torch.Tensor)}
