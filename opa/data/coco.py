"""Instance-segmentation samples from COCO files: pseudo labels for training, ground truth for scoring.

The pseudo labels (``labels/pseudo_<split>.json``) and the ground truth
converted by :func:`ground_truth_coco` are both COCO instances files over the
stored frames, so one reader serves training and evaluation and any COCO
tool can open them.
"""
from __future__ import annotations

import contextlib
import io
import math
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from opa.data.store import Store, decode_mask
from opa.io import read_image, read_json


def quiet_coco(path_or_dict: str | Path | dict[str, Any]):
    """A pycocotools COCO object, without its chatter on stdout."""
    from pycocotools.coco import COCO

    with contextlib.redirect_stdout(io.StringIO()):
        if isinstance(path_or_dict, dict):
            coco = COCO()
            coco.dataset = path_or_dict
            coco.createIndex()
            return coco
        return COCO(str(path_or_dict))


def _resize_mask(mask: np.ndarray, size: int) -> np.ndarray:
    if mask.shape == (size, size):
        return mask.astype(bool)
    return cv2.resize(mask.astype(np.float32), (size, size), interpolation=cv2.INTER_AREA) >= 0.5


def load_image(root: Path, file_name: str, size: int) -> torch.Tensor:
    """A stored frame as the model sees it: (3, S, S) float RGB in [0, 1], bilinear resize."""
    frame = read_image(Path(root) / file_name)
    if frame.shape[:2] != (size, size):
        frame = cv2.resize(frame, (size, size), interpolation=cv2.INTER_LINEAR)
    return torch.from_numpy(frame).permute(2, 0, 1).float().div_(255.0)


class CocoInstances(Dataset):
    """Frames and their instance targets at model resolution, from a COCO file.

    Returns ``(image (3, S, S) float RGB in [0, 1], target)`` with target
    ``boxes`` (M, 4) xyxy pixels, ``masks`` (M, S, S) uint8 and ``image_id``,
    the form torchvision's Mask R-CNN trains on. Images with no annotation are
    kept: they teach the detector what background looks like.
    """

    def __init__(self, root: str | Path, coco_file: str | Path, size: int,
                 videos: Sequence[str] | None = None, skip_empty: bool = False):
        self.root = Path(root)
        self.path = Path(coco_file)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such COCO file (run `opa pseudo-label {self.root}` first)")
        data = read_json(self.path)
        try:
            images = data["images"]
            anns = data["annotations"]
        except KeyError as err:
            raise ValueError(f"{self.path}: not a COCO instances file (missing {err})") from None
        if videos is not None:
            keep = set(videos)
            images = [im for im in images if im.get("video") in keep]
        self.size = size
        self.images = sorted(images, key=lambda im: im["id"])
        by_image: dict[int, list[dict[str, Any]]] = {im["id"]: [] for im in self.images}
        for a in anns:
            if a["image_id"] in by_image and not a.get("iscrowd", 0):
                by_image[a["image_id"]].append(a)
        self.anns = by_image
        if skip_empty:
            self.images = [im for im in self.images if self.anns[im["id"]]]

    def __len__(self) -> int:
        return len(self.images)

    def image(self, i: int) -> torch.Tensor:
        return load_image(self.root, self.images[i]["file_name"], self.size)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return self.image(i), self.target(i)

    def index(self) -> dict[tuple[str, int], int]:
        """(video, frame) -> sample index, for the images that name them."""
        return {(im["video"], im["frame"]): i for i, im in enumerate(self.images) if "video" in im}

    def target(self, i: int) -> dict[str, torch.Tensor]:
        """Instance target of sample ``i`` at model resolution."""
        im = self.images[i]
        sx, sy = self.size / im["width"], self.size / im["height"]
        boxes, masks = [], []
        for a in self.anns[im["id"]]:
            x, y, w, h = a["bbox"]
            box = [x * sx, y * sy, (x + w) * sx, (y + h) * sy]
            if box[2] - box[0] < 1 or box[3] - box[1] < 1:
                continue  # too thin at model resolution to learn from
            boxes.append(box)
            masks.append(_resize_mask(decode_mask(a["segmentation"]), self.size))
        target = {
            "boxes": torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4),
            "masks": torch.from_numpy(np.stack(masks).astype(np.uint8)) if masks
            else torch.zeros((0, self.size, self.size), dtype=torch.uint8),
            "image_id": torch.tensor(im["id"]),
        }
        return target


def moving_share(coco: dict[str, Any]) -> dict[str, dict[int, float]]:
    """Per video and frame of a pseudo-label COCO dict (``opa pseudo-label``), the share of the frame its masks
    cover: how much the optical flow saw move there. No annotation is read, only what the method itself made."""
    area: dict[int, float] = {}
    for a in coco["annotations"]:
        area[a["image_id"]] = area.get(a["image_id"], 0.0) + float(a["area"])
    out: dict[str, dict[int, float]] = {}
    for im in coco["images"]:
        if "video" in im and "frame" in im:
            out.setdefault(im["video"], {})[int(im["frame"])] = area.get(im["id"], 0.0) / (im["height"] * im["width"])
    return out


def empty_target(size: int) -> dict[str, torch.Tensor]:
    """The target of a frame without pseudo labels (e.g. a video's last frame: no flow to a successor)."""
    return {"boxes": torch.zeros((0, 4)), "masks": torch.zeros((0, size, size), dtype=torch.uint8),
            "image_id": torch.tensor(-1)}


def collate_instances(batch):
    images, targets = zip(*batch)
    return torch.stack(images), list(targets)


def _angle_deg(q0: Sequence[float], q1: Sequence[float]) -> float:
    dot = abs(float(np.dot(np.asarray(q0), np.asarray(q1))))
    return math.degrees(2 * math.acos(min(1.0, dot)))


def ground_truth_coco(root: str | Path, split: str, every: int = 1, move_px: float = 1.0,
                      move_deg: float = 5.0) -> dict[str, Any]:
    """The simulator's ground truth of a split as a COCO instances dict, for COCO AP.

    Every visible object of every ``every``-th frame is an annotation — static
    ones too, which is the point: the segmenter learns from moving objects and
    must find all of them. Each annotation carries ``moving``: whether its
    projected centre moves more than ``move_px`` stored-frame pixels or it
    turns more than ``move_deg`` degrees to the next frame (the last frame
    compares with the one before).
    """
    st = Store(root)
    images, anns = [], []
    for rec in st.videos(split):
        gt = st.ground_truth(rec.name)
        if gt is None:
            continue
        for t in range(0, rec.num_frames, every):
            image_id = len(images) + 1
            images.append({"id": image_id, "file_name": f"videos/{rec.name}/frames/{t:05d}.png",
                           "width": rec.width, "height": rec.height, "video": rec.name, "frame": t})
            u = t + 1 if t + 1 < rec.num_frames else t - 1
            for obj, nxt in zip(gt["frames"][t], gt["frames"][max(u, 0)]):
                if not obj["visible"] or obj.get("mask") is None:
                    continue
                x0, y0, x1, y1 = obj["box"]
                moved = float(np.hypot(*(np.subtract(obj["center"], nxt["center"])))) > move_px
                if obj.get("quaternion") and nxt.get("quaternion"):
                    moved = moved or _angle_deg(obj["quaternion"], nxt["quaternion"]) > move_deg
                anns.append({
                    "id": len(anns) + 1, "image_id": image_id, "category_id": 1,
                    "segmentation": obj["mask"], "area": int(obj.get("area") or decode_mask(obj["mask"]).sum()),
                    "bbox": [x0, y0, x1 - x0, y1 - y0], "iscrowd": 0, "moving": bool(moved),
                    "object_id": obj["id"],
                })
    return {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "object"}]}
