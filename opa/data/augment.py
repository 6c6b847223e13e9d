"""Mirror, zoom and photometric augmentation of the segmenter's training frames (beyond the paper).

The segmenter learns what an object is from one renderer's look; the videos it is judged on come
from others (other textures, lights, camera). Mirroring a frame left-right gives another physically
valid scene; zooming about the centre shows the objects nearer and farther, as another camera
would; jittering brightness, contrast, saturation and hue shows them under other lights and
surfaces, so that "object" is learnt from shape and boundaries more than from the training look's
colours and sizes. torchvision's ``transforms.v2`` moves the boxes and masks with the frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.utils.data import Dataset
from torchvision import tv_tensors
from torchvision.transforms import v2
from torchvision.transforms.v2 import functional as F

from opa.config import option


@dataclass
class AugmentConfig:
    flip: float = option(0.0, "probability of mirroring a training frame left-right, its boxes and masks with it")
    scale: float = option(0.0, "zoom: each frame scaled about its centre by U(1 - s, 1 + s), the border it uncovers "
                               "filled with the frame's mean colour; objects zoomed out of the frame are dropped")
    brightness: float = option(0.0, "ColorJitter's brightness: each frame's brightness scaled by U(1 - b, 1 + b)")
    contrast: float = option(0.0, "ColorJitter's contrast, likewise")
    saturation: float = option(0.0, "ColorJitter's saturation, likewise")
    hue: float = option(0.0, "ColorJitter's hue: the hue shifted by U(-h, h) turns of the colour wheel (at most 0.5)")

    def __post_init__(self) -> None:
        if not 0 <= self.flip <= 1:
            raise ValueError(f"augment.flip is a probability, got {self.flip}")
        if not 0 <= self.scale < 1:
            raise ValueError(f"augment.scale must be in [0, 1) (a zoom of U(1 - s, 1 + s)), got {self.scale}")
        if min(self.brightness, self.contrast, self.saturation) < 0 or not 0 <= self.hue <= 0.5:
            raise ValueError(f"augment: brightness, contrast and saturation must be >= 0 and hue in [0, 0.5], got "
                             f"{self.brightness}, {self.contrast}, {self.saturation}, {self.hue}")

    @property
    def jitters(self) -> bool:
        return max(self.brightness, self.contrast, self.saturation, self.hue) > 0

    @property
    def active(self) -> bool:
        return self.flip > 0 or self.scale > 0 or self.jitters


class Augmented(Dataset):
    """``dataset``'s ``(image (3, S, S) in [0, 1], target with boxes xyxy and masks)`` samples, augmented.

    The draws come from torch's global generator, which the training loop seeds (and, in data-loading
    workers, Lightning seeds per worker), so a run repeats.
    """

    def __init__(self, dataset: Dataset, cfg: AugmentConfig):
        self.dataset, self.cfg = dataset, cfg
        self.flip = v2.RandomHorizontalFlip(cfg.flip) if cfg.flip > 0 else None
        self.jitter = v2.ColorJitter(cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue) if cfg.jitters else None

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, i: int) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        image, target = self.dataset[i]
        size = tuple(image.shape[-2:])
        boxes = tv_tensors.BoundingBoxes(target["boxes"], format="XYXY", canvas_size=size)
        masks = tv_tensors.Mask(target["masks"])
        image = tv_tensors.Image(image)
        if self.flip is not None:
            image, boxes, masks = self.flip(image, boxes, masks)
        if self.cfg.scale > 0:
            image, boxes, masks = self._zoom(image, boxes, masks)
        if self.jitter is not None:
            image = self.jitter(image)
        return image.as_subclass(torch.Tensor).clamp_(0, 1), {
            **target, "boxes": boxes.as_subclass(torch.Tensor), "masks": masks.as_subclass(torch.Tensor)}

    def _zoom(self, image: tv_tensors.Image, boxes: tv_tensors.BoundingBoxes, masks: tv_tensors.Mask
              ) -> tuple[tv_tensors.Image, tv_tensors.BoundingBoxes, tv_tensors.Mask]:
        """Scale about the centre by U(1 - s, 1 + s); keep the objects with a mask pixel and a box >= 1 px left."""
        s = self.cfg.scale
        factor = float(torch.empty(()).uniform_(1 - s, 1 + s))
        # A constant border the frame's own mean colour: black would be an edge no camera shows.
        fill = [float(c) for c in image.mean((1, 2))]
        zoom = dict(angle=0.0, translate=[0, 0], scale=factor, shear=[0.0, 0.0])
        image = F.affine(image, **zoom, interpolation=v2.InterpolationMode.BILINEAR, fill=fill)
        boxes = F.affine(boxes, **zoom)
        masks = F.affine(masks, **zoom, fill=0)  # nearest-neighbour for masks
        keep = ((masks.flatten(1).sum(1) > 0) & (boxes[:, 2] - boxes[:, 0] >= 1) & (boxes[:, 3] - boxes[:, 1] >= 1))
        return image, tv_tensors.wrap(boxes[keep], like=boxes), tv_tensors.wrap(masks[keep], like=masks)
