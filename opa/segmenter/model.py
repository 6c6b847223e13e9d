"""The instance segmenter: a one-class Mask R-CNN (torchvision) that finds the objects of a frame.

In the paper (Sec. 3.1) the segmenter takes an image and gives, per detected object
instance, a box ``x_seg`` and a patch ``p_seg = (f_seg, m_seg)``: ``f_seg`` the
object's RoIAlign features (256 x 14 x 14, the mask head's input; "patch size 14")
and ``m_seg`` its mask, a foreground probability per location (28 x 28 in box
coordinates). It is fine-tuned on the pseudo ground truth with the Mask R-CNN
losses ``L_seg = L_cls + L_box + L_mask + L_obj + L_reg``, and in OPA's joint
training the prediction losses flow back into it through ``f_seg`` and ``m_seg``.

Public interface (everything else here is private)::

    seg = build_segmenter(SegmenterConfig())
    dets = seg.detect(images)                 # list[Detections], one per image, >= 1 each unless all background
    dets = seg.detect_targets(images)         # the same, no gradient, BatchNorm statistics untouched
    f, m = seg.patches(images, boxes)         # p_seg at given boxes (future frames, GT boxes)
    losses = seg.losses(images, targets)      # {"L_cls", "L_box", "L_mask", "L_obj", "L_reg", "L_seg"}
    dets, losses = seg.detect_and_losses(images, targets)   # both from one backbone pass

``images`` are **RGB** float tensors in [0, 1], (B, 3, H, W) (or a list of (3, H, W)).
torchvision's detection models normalise internally with the ImageNet RGB mean and
std, so frames go in exactly as the clip dataset gives them. (The authors fed RGB
frames to Detectron2 weights trained on BGR; torchvision's weights are RGB, so that
defect cannot happen here.) Images are resized so that their longer side is
``image_size`` (a no-op for 112 px frames at the default), never to torchvision's
800 px; where ``detect_size`` is set, :meth:`detect`, :meth:`detect_targets` and
:meth:`patches` resize to it instead (beyond the paper: a segmenter trained at a small
size finds small objects better on a larger copy of the frame), while the losses stay at
``image_size``. Boxes going in and out are xyxy in pixels of the images as given.

The module's train/eval mode does not change what these functions compute (the
proposal budgets are the same in both modes); it only switches BatchNorm when the
backbone is randomly initialised (pretrained backbones use frozen BatchNorm).
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.models import MobileNet_V3_Large_Weights, ResNet18_Weights, ResNet50_Weights
from torchvision.models.detection import MaskRCNN, MaskRCNN_ResNet50_FPN_Weights
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import mobilenet_backbone, resnet_fpn_backbone
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
from torchvision.models.detection.roi_heads import fastrcnn_loss, maskrcnn_loss
from torchvision.models.detection.rpn import concat_box_prediction_layers
from torchvision.models.detection.transform import GeneralizedRCNNTransform, resize_boxes
from torchvision.ops import MultiScaleRoIAlign, boxes as box_ops
from torchvision.ops.misc import FrozenBatchNorm2d

from opa.config import option

Backbone = Literal["resnet50", "resnet18", "mobilenet_v3"]

# Feature maps of torchvision's FPN backbones: ResNet gives C2..C5 (strides 4..32)
# plus a max-pooled level, MobileNetV3 only its last two stages plus pooling.
_RESNET_LEVELS = ("0", "1", "2", "3", "pool")
_MOBILENET_LEVELS = ("0", "1", "pool")
# Candidates per FPN level before the RPN's NMS (torchvision's training value). At
# 112-128 px there are about 4,000 anchors in all, so this keeps nearly all of them.
_PRE_NMS_PER_LEVEL = 2000
# The backbone's ImageNet weights (torchvision's builders use these enums too).
_IMAGENET = {
    "resnet18": ResNet18_Weights.IMAGENET1K_V1,
    "resnet50": ResNet50_Weights.IMAGENET1K_V1,
    "mobilenet_v3": MobileNet_V3_Large_Weights.IMAGENET1K_V1,
}
_COCO = MaskRCNN_ResNet50_FPN_Weights.COCO_V1
# Layers whose shape depends on the number of classes: re-initialised for our two.
_CLASS_SPECIFIC = (
    "roi_heads.box_predictor.cls_score.",
    "roi_heads.box_predictor.bbox_pred.",
    "roi_heads.mask_predictor.mask_fcn_logits.",
)
LOSS_NAMES = {  # the paper's names for torchvision's losses
    "L_cls": "loss_classifier",
    "L_box": "loss_box_reg",
    "L_mask": "loss_mask",
    "L_obj": "loss_objectness",
    "L_reg": "loss_rpn_box_reg",
}


@dataclass
class SegmenterConfig:
    backbone: Backbone = option(
        "resnet18", "resnet50: the paper's ResNet-50-FPN; resnet18: ResNet-18-FPN, for CPUs; mobilenet_v3: MobileNetV3-Large-FPN")
    init: Literal["coco", "imagenet", "none"] = option(
        "imagenet", "coco: torchvision's COCO Mask R-CNN (resnet50 only), heads for 1 class re-initialised; "
        "imagenet: ImageNet backbone, new FPN and heads; none: random")
    weights: str | None = option(
        None, "local weights file: a full Mask R-CNN state dict (init coco) or a backbone state dict (init imagenet); "
        "unset: torchvision's file in its cache, TORCH_HOME/hub/checkpoints (never downloaded)")
    norm: Literal["batch", "affine"] = option(
        "batch", "the backbone's normalisation under init none (pretrained backbones keep frozen BatchNorm): batch: "
        "BatchNorm, each batch's statistics in training, their running average in test; affine: a learnt scale "
        "and shift per channel, no statistics, one computation in training and test (for batches of a few frames)")
    image_size: int = option(112, "images are resized so that their longer side is this many pixels")
    detect_size: int | None = option(
        None, "where set, detect() and patches() resize images to this longer side instead of image_size (the "
              "losses, and so training, stay at image_size): a larger copy of the frame shows small objects over "
              "more feature cells. unset: image_size")
    size_divisible: int = option(32, "the batch is zero-padded to a multiple of this (32 keeps FPN strides exact)")
    trainable_backbone_layers: int = option(
        3, "backbone stages that train, from the top (resnet 0-5, mobilenet_v3 0-6); init none trains all")
    anchor_sizes: tuple[int, ...] = option(
        (8, 16, 32, 64, 128), "RPN anchor sizes in pixels of the resized image, one per FPN level "
        "(mobilenet_v3: all of them on each of its 3 levels)")
    aspect_ratios: tuple[float, ...] = option((0.5, 1.0, 2.0), "RPN anchor aspect ratios (h/w); coco init needs 3")
    proposals_train: int = option(2000, "RPN proposals per image kept after NMS for the losses")
    proposals_detect: int = option(
        300, "RPN proposals per image scored by the box head in detect() (torchvision: 1000 at 800 px, 150 at 320 px)")
    rois_per_image: int = option(128, "RoIs sampled per image for the box and mask losses (authors: 128)")
    box_head_width: int = option(
        1024, "width of the box head's two fully connected layers (torchvision's and the authors': 1024); "
              "its first layer (256 x 7 x 7 -> width) is the largest matrix product of a CPU training step")
    mask_head_width: int = option(
        256, "channels of the mask head's four 3 x 3 convolutions (torchvision's: 256). f_seg, the mask head's "
             "RoIAlign input, keeps the FPN's 256 channels either way")
    roi_sampling: int = option(2, "RoIAlign samples per bin side (torchvision's 2). On a CPU, RoIAlign's backward "
                                  "is the largest part of a training step; 1 does a quarter of its work, and at "
                                  "112 px a bin spans under one feature cell anyway")
    detections_per_image: int = option(10, "most detections per image")
    score_thresholds: tuple[float, ...] = option(
        (0.7, 0.5, 0.3, 0.05, 0.0), "score thresholds tried in turn until an image has a detection (authors' fallback)")
    nms_thresh: float = option(0.5, "IoU threshold of the detections' non-maximum suppression")
    max_area: float = option(
        0.5, "a detection whose box covers more than this fraction of the image is background (a camera's pan, "
             "the whole scene), never kept; an image with nothing smaller has no detection. 1: keep every box")

    def __post_init__(self) -> None:
        if self.norm != "batch" and self.init != "none":
            raise ValueError(f"norm {self.norm!r} is for a random backbone (init none); init {self.init!r} keeps "
                             f"its weights' frozen BatchNorm")
        if self.image_size < 32:
            raise ValueError(f"image_size must be at least 32, got {self.image_size}")
        if self.detect_size is not None and self.detect_size < 32:
            raise ValueError(f"detect_size must be at least 32 (or unset), got {self.detect_size}")
        if self.size_divisible < 1:
            raise ValueError(f"size_divisible must be positive, got {self.size_divisible}")
        if not self.score_thresholds or any(not 0.0 <= t <= 1.0 for t in self.score_thresholds):
            raise ValueError(f"score_thresholds must be values in [0, 1], got {self.score_thresholds}")
        if list(self.score_thresholds) != sorted(self.score_thresholds, reverse=True):
            raise ValueError(f"score_thresholds must decrease, got {self.score_thresholds}")
        if not self.anchor_sizes or not self.aspect_ratios or min(self.anchor_sizes) <= 0 or min(self.aspect_ratios) <= 0:
            raise ValueError("anchor_sizes and aspect_ratios must be non-empty and positive")
        if self.backbone != "mobilenet_v3" and len(self.anchor_sizes) != len(_RESNET_LEVELS):
            raise ValueError(f"anchor_sizes needs one size per FPN level ({len(_RESNET_LEVELS)}), got {self.anchor_sizes}")
        if self.init == "coco" and (self.box_head_width, self.mask_head_width) != (1024, 256):
            raise ValueError(f"init 'coco' needs box_head_width 1024 and mask_head_width 256 (the COCO heads' "
                             f"shapes), got {self.box_head_width} and {self.mask_head_width}")
        for name in ("proposals_train", "proposals_detect", "rois_per_image", "detections_per_image", "roi_sampling",
                     "box_head_width", "mask_head_width"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0.0 < self.nms_thresh <= 1.0:
            raise ValueError(f"nms_thresh must be in (0, 1], got {self.nms_thresh}")
        if not 0.0 < self.max_area <= 1.0:
            raise ValueError(f"max_area must be in (0, 1] (a fraction of the image), got {self.max_area}")


@dataclass
class Detections:
    """The objects found in one image: ``x_seg`` and ``p_seg = (f_seg, m_seg)`` per instance.

    boxes:    (N, 4) ``x_seg``, xyxy in pixels of the input image (detached).
    scores:   (N,) probability of "object" from the box head (carries the box head's graph).
    masks:    (N, 28, 28) ``m_seg``, foreground probability in box coordinates (differentiable).
    features: (N, 256, 14, 14) ``f_seg``, the mask head's RoIAlign features (differentiable).
    motion:   (N, 2) or None: with ``model.movers`` (opa.model.movers) each object's motion (dx, dy) in pixels since
              the frame before, as the flow between the two frames measured it (zero: it did not move).
    by_motion: (N,) bool or None: the rows found by their motion rather than by the segmenter.
    """

    boxes: Tensor
    scores: Tensor
    masks: Tensor
    features: Tensor
    motion: Tensor | None = None
    by_motion: Tensor | None = None

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


@dataclass
class _Encoded:
    """One backbone pass: the resized, padded batch, its FPN features and the sizes to map back to."""

    images: ImageList
    features: OrderedDict[str, Tensor]
    original_sizes: list[tuple[int, int]]
    targets: list[dict[str, Tensor]] | None


class Segmenter(nn.Module):
    """A one-class Mask R-CNN with the interface OPA needs (see the module docstring).

    Built by :func:`build_segmenter`. The torchvision model is ``self.model``; this
    class drives its parts (transform, backbone, RPN, RoI heads) itself so that the
    mask head's RoIAlign features are exposed, detection and losses do not depend on
    the module's mode, and one backbone pass can serve both.
    """

    def __init__(self, cfg: SegmenterConfig, model: MaskRCNN) -> None:
        super().__init__()
        self.cfg = cfg
        self.model = model
        t = model.transform
        self._detect_transform = None if cfg.detect_size is None else GeneralizedRCNNTransform(
            cfg.detect_size, cfg.detect_size, t.image_mean, t.image_std, size_divisible=t.size_divisible)

    # ---- public interface -------------------------------------------------------------

    def forward(self, images: Tensor | Sequence[Tensor]) -> list[Detections]:
        """Same as :meth:`detect`."""
        return self.detect(images)

    def detect(self, images: Tensor | Sequence[Tensor]) -> list[Detections]:
        """``x_seg`` and ``p_seg = (f_seg, m_seg)`` of the objects in each image; at least one per image
        where anything smaller than ``max_area`` of it is found.

        images: RGB float in [0, 1], (B, 3, H, W). Boxes covering more than ``max_area`` of the
        image are background and dropped first. Scores are thresholded at the first of
        ``score_thresholds`` that leaves a detection (the authors' 0.7, 0.5, 0.3, 0.05, 0.0),
        then NMS at ``nms_thresh`` and the best ``detections_per_image``. Should the box
        head leave no box at all (all regressed to nothing or to background), the RPN's
        proposals no larger than ``max_area`` are used, scored by the box head; with none of
        those either, one whole-image box with score 0 where ``max_area`` is 1, else no
        detection (OPA's entities are then all invalid, as below ``model.min_score``, and G
        copies the frame). Gradients flow from ``masks`` and ``features`` into the backbone.
        """
        enc = self._encode(images)
        proposals, _ = self._propose(enc, with_losses=False)
        return self._detect(enc, proposals)

    @torch.no_grad()
    def detect_targets(self, images: Tensor | Sequence[Tensor]) -> list[Detections]:
        """:meth:`detect` for targets only: no gradient, and BatchNorm's running statistics left alone.

        OPA runs this on the real future frames to pick the targets of L_con (Eq. 2) and u
        (Eq. 10). Under a randomly initialised backbone (trainable BatchNorm) a train-mode
        pass would fold those frames into the running statistics; here BatchNorm normalises
        with the statistics it has, as it does at test time.
        """
        norms = [m for m in self.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.training]
        for m in norms:
            m.eval()
        try:
            return self.detect(images)
        finally:
            for m in norms:
                m.train()

    def patches(self, images: Tensor | Sequence[Tensor], boxes: Sequence[Tensor]) -> tuple[Tensor, Tensor]:
        """``p_seg = (f_seg, m_seg)`` at given boxes: ((N, 256, 14, 14), (N, 28, 28)), differentiable.

        boxes: one (N_i, 4) xyxy pixel tensor per image (N_i may be 0); the rows of the
        outputs follow the images, then the boxes, in order. Used on future frames (at
        the boxes the dynamics predicts) and for the ground-truth-box variants.
        """
        enc = self._encode(images)
        if len(boxes) != len(enc.original_sizes):
            raise ValueError(f"patches: {len(boxes)} box tensors for {len(enc.original_sizes)} images")
        scaled = []
        for b, original, resized in zip(boxes, enc.original_sizes, enc.images.image_sizes):
            b = torch.as_tensor(b, dtype=torch.float32, device=enc.images.tensors.device).reshape(-1, 4)
            scaled.append(resize_boxes(b, original, resized))
        return self._mask_patches(enc, scaled)

    def losses(self, images: Tensor | Sequence[Tensor], targets: Sequence[dict[str, Tensor]]) -> dict[str, Tensor]:
        """The Mask R-CNN losses, named as in the paper, and ``L_seg``, their sum.

        targets: per image a dict with ``boxes`` (M, 4) float xyxy pixels and ``masks``
        (M, H, W) uint8/bool at the image's size; every object is of the one class, and
        M = 0 (an image without objects) is allowed. Returns ``L_cls`` (box classifier,
        log loss), ``L_box`` (box regression, smooth L1), ``L_mask`` (per-pixel binary
        cross-entropy), ``L_obj`` (RPN objectness), ``L_reg`` (RPN box regression) and
        ``L_seg = L_cls + L_box + L_mask + L_obj + L_reg``.
        """
        enc = self._encode(images, targets)
        proposals, rpn_losses = self._propose(enc, with_losses=True)
        return self._total({**rpn_losses, **self._roi_losses(enc, proposals)})

    def detect_and_losses(
        self, images: Tensor | Sequence[Tensor], targets: Sequence[dict[str, Tensor]]
    ) -> tuple[list[Detections], dict[str, Tensor]]:
        """:meth:`detect` and :meth:`losses` of the same images from one backbone and RPN pass (at ``image_size``,
        where the losses are, whatever ``detect_size`` says)."""
        enc = self._encode(images, targets)
        proposals, rpn_losses = self._propose(enc, with_losses=True)
        losses = self._total({**rpn_losses, **self._roi_losses(enc, proposals)})
        return self._detect(enc, proposals), losses

    # ---- private: the Mask R-CNN parts, driven directly -----------------------------------

    def _encode(self, images: Tensor | Sequence[Tensor], targets: Sequence[dict[str, Tensor]] | None = None) -> _Encoded:
        """Normalise and resize (torchvision's transform), pad, and run backbone + FPN once."""
        device = next(self.model.parameters()).device
        imgs = _check_images(images, device)
        original_sizes = [(int(i.shape[-2]), int(i.shape[-1])) for i in imgs]
        prepared = None if targets is None else _prepare_targets(targets, original_sizes, device)
        # Losses at the training size; detections and patches at detect_size where it is set.
        transform = self.model.transform if targets is not None or self._detect_transform is None \
            else self._detect_transform
        image_list, prepared = transform(imgs, prepared)
        features = self.model.backbone(image_list.tensors)
        return _Encoded(image_list, features, original_sizes, prepared)

    def _propose(self, enc: _Encoded, with_losses: bool) -> tuple[list[Tensor], dict[str, Tensor]]:
        """RPN proposals (sorted by objectness, NMS'd) and, with targets, ``L_obj`` and ``L_reg``.

        The body of torchvision's ``RegionProposalNetwork.forward``, without its mode
        switch: losses whenever targets are given, proposals always.
        """
        rpn = self.model.rpn
        levels = list(enc.features.values())
        objectness, deltas = rpn.head(levels)
        anchors = rpn.anchor_generator(enc.images, levels)
        per_level = [int(o[0].numel()) for o in objectness]
        objectness, deltas = concat_box_prediction_layers(objectness, deltas)
        # Proposals carry no gradient (Faster R-CNN's approximate joint training).
        proposals = rpn.box_coder.decode(deltas.detach(), anchors).view(len(anchors), -1, 4)
        boxes, _ = rpn.filter_proposals(proposals, objectness, enc.images.image_sizes, per_level)
        if not with_losses:
            return boxes, {}
        assert enc.targets is not None
        labels, matched_gt = rpn.assign_targets_to_anchors(anchors, enc.targets)
        regression_targets = rpn.box_coder.encode(matched_gt, anchors)
        l_obj, l_reg = rpn.compute_loss(objectness, deltas, labels, regression_targets)
        return boxes, {"L_obj": l_obj, "L_reg": l_reg}

    def _roi_losses(self, enc: _Encoded, proposals: list[Tensor]) -> dict[str, Tensor]:
        """``L_cls``, ``L_box`` on ``rois_per_image`` sampled RoIs, ``L_mask`` on their positives."""
        heads = self.model.roi_heads
        targets = enc.targets
        assert targets is not None
        sizes = enc.images.image_sizes
        rois, matched, labels, regression_targets = heads.select_training_samples(proposals, targets)
        class_logits, box_regression = heads.box_predictor(heads.box_head(heads.box_roi_pool(enc.features, rois, sizes)))
        l_cls, l_box = fastrcnn_loss(class_logits, box_regression, labels, regression_targets)
        positive = [torch.where(lab > 0)[0] for lab in labels]
        mask_rois = [r[p] for r, p in zip(rois, positive)]
        mask_matched = [m[p] for m, p in zip(matched, positive)]
        mask_logits = heads.mask_predictor(heads.mask_head(heads.mask_roi_pool(enc.features, mask_rois, sizes)))
        l_mask = maskrcnn_loss(
            mask_logits, mask_rois, [t["masks"] for t in targets], [t["labels"] for t in targets], mask_matched)
        return {"L_cls": l_cls, "L_box": l_box, "L_mask": l_mask}

    @staticmethod
    def _total(losses: dict[str, Tensor]) -> dict[str, Tensor]:
        out = {k: losses[k] for k in LOSS_NAMES}
        out["L_seg"] = sum(out.values(), torch.zeros((), device=out["L_cls"].device))
        return out

    def _detect(self, enc: _Encoded, proposals: list[Tensor]) -> list[Detections]:
        heads = self.model.roi_heads
        sizes = enc.images.image_sizes
        # Proposals come sorted by objectness, so this keeps the best ones.
        proposals = [p[: self.cfg.proposals_detect] for p in proposals]
        class_logits, box_regression = heads.box_predictor(
            heads.box_head(heads.box_roi_pool(enc.features, proposals, sizes)))
        decoded = heads.box_coder.decode(box_regression, proposals)  # (R, classes, 4)
        # Class 1 is "object". Boxes are detached: RoIAlign does not backpropagate into
        # its box coordinates, and Mask R-CNN trains the box head through L_box alone.
        scores = F.softmax(class_logits, -1)[:, 1]
        per_image = [len(p) for p in proposals]
        boxes, kept_scores = [], []
        for b, s, p, size in zip(decoded[:, 1].detach().split(per_image), scores.split(per_image), proposals, sizes):
            b, s = self._select(b, s, p, size)
            boxes.append(b)
            kept_scores.append(s)
        features, masks = self._mask_patches(enc, boxes)
        counts = [len(b) for b in boxes]
        return [
            Detections(boxes=resize_boxes(b, resized, original), scores=s, masks=m, features=f)
            for b, s, m, f, resized, original in zip(
                boxes, kept_scores, masks.split(counts), features.split(counts), sizes, enc.original_sizes)
        ]

    def _select(self, boxes: Tensor, scores: Tensor, proposals: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
        """The score-threshold fallback of one image over the boxes no larger than ``max_area`` of it; zero boxes
        only where every box and proposal is larger (the image is background)."""
        cfg = self.cfg
        h, w = size
        limit = cfg.max_area * h * w
        boxes = box_ops.clip_boxes_to_image(boxes, size)
        valid = box_ops.remove_small_boxes(boxes, min_size=1e-2)
        # Before the thresholds and NMS: a background box must neither win the fallback nor suppress an object.
        valid = valid[box_ops.box_area(boxes[valid]) <= limit]
        for threshold in cfg.score_thresholds:
            idx = valid[scores[valid] > threshold]
            if idx.numel():
                keep = idx[box_ops.nms(boxes[idx], scores[idx].detach(), cfg.nms_thresh)][: cfg.detections_per_image]
                return boxes[keep], scores[keep]
        # Every regressed box is empty, background or scored at/below the last threshold: take the
        # RPN's own boxes instead, ranked by the box head's score.
        small = torch.nonzero(box_ops.box_area(proposals.reshape(-1, 4)) <= limit).flatten()
        if small.numel():
            keep = small[box_ops.nms(proposals[small], scores[small].detach(), cfg.nms_thresh)]
            keep = keep[: cfg.detections_per_image]
            return proposals[keep], scores[keep]
        # No proposals (cannot happen with finite outputs): the whole image, score 0, unless that is background.
        if h * w <= limit:
            return boxes.new_tensor([[0.0, 0.0, float(w), float(h)]]), scores.new_zeros(1)
        return boxes.new_zeros(0, 4), scores[:0]

    def _mask_patches(self, enc: _Encoded, boxes: list[Tensor]) -> tuple[Tensor, Tensor]:
        """f_seg = mask RoIAlign of the FPN features; m_seg = sigmoid of the mask head's class-1 logits."""
        heads = self.model.roi_heads
        features = heads.mask_roi_pool(enc.features, boxes, enc.images.image_sizes)
        logits = heads.mask_predictor(heads.mask_head(features))
        return features, logits[:, 1].sigmoid()


# ---- inputs ---------------------------------------------------------------------------------


def _check_images(images: Tensor | Sequence[Tensor], device: torch.device) -> list[Tensor]:
    if isinstance(images, Tensor):
        if images.dim() != 4:
            raise ValueError(f"images must be (B, 3, H, W), got shape {tuple(images.shape)}")
        images = list(images)
    out = []
    for i, img in enumerate(images):
        if img.dim() != 3 or img.shape[0] != 3:
            raise ValueError(f"image {i}: expected (3, H, W) RGB, got shape {tuple(img.shape)}")
        if not img.is_floating_point():
            raise ValueError(f"image {i}: expected float RGB in [0, 1], got {img.dtype}")
        out.append(img.to(device))
    if not out:
        raise ValueError("no images")
    return out


def _prepare_targets(
    targets: Sequence[dict[str, Tensor]], sizes: list[tuple[int, int]], device: torch.device
) -> list[dict[str, Tensor]]:
    """Copies in torchvision's form: float boxes, uint8 masks, labels all 1; checked against the images."""
    if len(targets) != len(sizes):
        raise ValueError(f"{len(targets)} targets for {len(sizes)} images")
    out = []
    for i, (t, (h, w)) in enumerate(zip(targets, sizes)):
        boxes = torch.as_tensor(t["boxes"], dtype=torch.float32, device=device).reshape(-1, 4)
        masks = torch.as_tensor(t["masks"], device=device)
        masks = masks.reshape(0, h, w) if masks.numel() == 0 else masks
        if masks.dim() != 3 or tuple(masks.shape[-2:]) != (h, w) or len(masks) != len(boxes):
            raise ValueError(
                f"target {i}: masks must be ({len(boxes)}, {h}, {w}) to match its boxes and image, "
                f"got {tuple(masks.shape)}")
        if len(boxes) and bool((boxes[:, 2:] <= boxes[:, :2]).any()):
            raise ValueError(f"target {i}: every box needs x1 > x0 and y1 > y0, got {boxes.tolist()}")
        labels = torch.ones(len(boxes), dtype=torch.int64, device=device)
        out.append({"boxes": boxes, "masks": masks.to(torch.uint8), "labels": labels})
    return out


# ---- building and initialising ---------------------------------------------------------------


def build_segmenter(cfg: SegmenterConfig, load_weights: bool = True) -> Segmenter:
    """A one-class Mask R-CNN (background + "object") initialised as ``cfg.init`` says.

    Weights are read from local files only: ``cfg.weights``, or torchvision's cache
    (``torch.hub.get_dir()/checkpoints/<file name of the weights URL>``). A missing
    file is a ``FileNotFoundError`` naming the path; nothing is ever downloaded.
    ``load_weights=False`` builds the same network without reading them, for a
    checkpoint that restores every weight anyway.
    """
    if cfg.init == "coco" and cfg.backbone != "resnet50":
        raise ValueError(
            f"init 'coco' needs backbone resnet50 (torchvision's COCO Mask R-CNN is ResNet-50-FPN), "
            f"got {cfg.backbone!r}; use init 'imagenet' or 'none'")
    if cfg.init == "coco" and len(cfg.aspect_ratios) != 3:
        raise ValueError(f"init 'coco' needs 3 aspect_ratios (the COCO RPN head's anchors per location), "
                         f"got {cfg.aspect_ratios}")
    if cfg.init == "none" and cfg.weights is not None:
        raise ValueError(f"weights {cfg.weights!r} given with init 'none'; use init 'coco' or 'imagenet' to load it")
    path = _weights_path(cfg) if cfg.init != "none" and load_weights else None  # fail before the slow build
    model = _build_model(cfg)
    if cfg.init == "coco":
        if path is not None:
            _load_full(model, path)
        # torchvision's COCO_V1 weights were trained with frozen BatchNorm at eps 0;
        # its own builder sets the same (models.detection._utils.overwrite_eps).
        for m in model.modules():
            if isinstance(m, FrozenBatchNorm2d):
                m.eps = 0.0
    elif cfg.init == "imagenet" and path is not None:
        _load_backbone(model, path)
    return Segmenter(cfg, model)


def _weights_path(cfg: SegmenterConfig) -> Path:
    """The local file to initialise from, checked to exist."""
    enum = _COCO if cfg.init == "coco" else _IMAGENET[cfg.backbone]
    what = "full Mask R-CNN state dict" if cfg.init == "coco" else f"{cfg.backbone} backbone state dict"
    if cfg.weights is not None:
        path = Path(cfg.weights).expanduser()
        if not path.is_file():
            raise FileNotFoundError(
                f"segmenter weights not found: {path} (weights= must be a local {what} for init {cfg.init!r})")
        return path
    path = Path(torch.hub.get_dir()) / "checkpoints" / Path(enum.url).name
    if not path.is_file():
        raise FileNotFoundError(
            f"segmenter {cfg.init} weights not found: {path}; download {enum.url} to that path "
            f"(TORCH_HOME sets the folder), or set weights=PATH to a local copy, or use init=none "
            f"(opa never downloads weights)")
    return path


class _Affine(nn.Module):
    """``norm: affine``: BatchNorm's learnt scale and shift per channel, without its statistics."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.weight[:, None, None] + self.bias[:, None, None]


def _norm_layer(cfg: SegmenterConfig):
    """The backbone's norm_layer (None: the backbone's own BatchNorm)."""
    if cfg.init != "none":
        return FrozenBatchNorm2d
    return _Affine if cfg.norm == "affine" else None


def _build_model(cfg: SegmenterConfig) -> MaskRCNN:
    """The architecture, randomly initialised (nothing is downloaded: weights=None throughout)."""
    pretrained = cfg.init != "none"
    norm = _norm_layer(cfg)
    if cfg.backbone == "mobilenet_v3":
        # As torchvision's builders: frozen BatchNorm under pretrained weights, trainable
        # otherwise (None = MobileNetV3's own BatchNorm settings), and a random backbone
        # trains all its stages.
        trainable = cfg.trainable_backbone_layers if pretrained else 6
        if not 0 <= trainable <= 6:
            raise ValueError(f"trainable_backbone_layers for mobilenet_v3 must be in 0..6, got {trainable}")
        backbone = mobilenet_backbone(
            backbone_name="mobilenet_v3_large", weights=None, fpn=True,
            norm_layer=norm, trainable_layers=trainable)
        levels = _MOBILENET_LEVELS
        sizes = (tuple(cfg.anchor_sizes),) * len(levels)
    else:
        trainable = cfg.trainable_backbone_layers if pretrained else 5
        if not 0 <= trainable <= 5:
            raise ValueError(f"trainable_backbone_layers for {cfg.backbone} must be in 0..5, got {trainable}")
        backbone = resnet_fpn_backbone(
            backbone_name=cfg.backbone, weights=None,
            norm_layer=norm or nn.BatchNorm2d, trainable_layers=trainable)
        levels = _RESNET_LEVELS
        sizes = tuple((s,) for s in cfg.anchor_sizes)
    pooled = [name for name in levels if name != "pool"]  # RoIs are pooled from the strided levels only
    box_pool = MultiScaleRoIAlign(featmap_names=pooled, output_size=7, sampling_ratio=cfg.roi_sampling)
    channels = backbone.out_channels
    return MaskRCNN(
        backbone,
        num_classes=None,  # the predictors below are for 2: background + "object"
        min_size=cfg.image_size,
        max_size=cfg.image_size,
        size_divisible=cfg.size_divisible,
        rpn_anchor_generator=AnchorGenerator(sizes, (tuple(cfg.aspect_ratios),) * len(levels)),
        # Same budgets in both modes, so train/eval mode does not change the outputs.
        rpn_pre_nms_top_n_train=_PRE_NMS_PER_LEVEL,
        rpn_pre_nms_top_n_test=_PRE_NMS_PER_LEVEL,
        rpn_post_nms_top_n_train=cfg.proposals_train,
        rpn_post_nms_top_n_test=cfg.proposals_train,
        box_roi_pool=box_pool,
        box_head=TwoMLPHead(channels * box_pool.output_size[0] ** 2, cfg.box_head_width),
        box_predictor=FastRCNNPredictor(cfg.box_head_width, 2),
        mask_roi_pool=MultiScaleRoIAlign(featmap_names=pooled, output_size=14, sampling_ratio=cfg.roi_sampling),
        mask_head=MaskRCNNHeads(channels, (cfg.mask_head_width,) * 4, 1),
        mask_predictor=MaskRCNNPredictor(cfg.mask_head_width, cfg.mask_head_width, 2),
        box_batch_size_per_image=cfg.rois_per_image,
        box_score_thresh=cfg.score_thresholds[-1],
        box_nms_thresh=cfg.nms_thresh,
        box_detections_per_img=cfg.detections_per_image,
    )


def _read_state_dict(path: Path) -> dict[str, Tensor]:
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise ValueError(f"{path}: not a state dict (a mapping of names to tensors)")
    return state


def _strip_prefix(state: dict[str, Tensor], prefix: str) -> None:
    """Drop ``prefix`` from every key, in place, when all keys have it (keeps torch's _metadata)."""
    if state and all(k.startswith(prefix) for k in state):
        for k in list(state):
            state[k[len(prefix):]] = state.pop(k)


def _load_full(model: MaskRCNN, path: Path) -> None:
    """Load a full Mask R-CNN state dict; class-specific layers of another shape stay freshly initialised.

    Takes torchvision's COCO file (91 classes: its predictors are re-initialised for
    our 2) as well as a 2-class checkpoint of this model (``Segmenter.state_dict()``
    or ``Segmenter.model.state_dict()``), which loads completely.
    """
    state = _read_state_dict(path)
    _strip_prefix(state, "model.")
    own = model.state_dict()
    skipped = [k for k in state if k.startswith(_CLASS_SPECIFIC) and k in own and state[k].shape != own[k].shape]
    for k in skipped:  # deleting in place keeps torch's version _metadata for the load hooks
        del state[k]
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as err:  # shape mismatches
        raise ValueError(f"{path}: not a Mask R-CNN ResNet-50-FPN state dict for these settings: {err}") from None
    missing = [k for k in missing if k not in skipped]
    if missing or unexpected:
        raise ValueError(
            f"{path}: not a Mask R-CNN ResNet-50-FPN state dict: missing {missing[:5]}, unexpected {unexpected[:5]}")


def _load_backbone(model: MaskRCNN, path: Path) -> None:
    """Load a classification backbone's state dict (torchvision's ImageNet format) into the FPN's body.

    The classifier (``fc.*`` / ``classifier.*``) is dropped; a MobileNet's ``features.``
    prefix is removed, as the body wraps ``features``. Also accepts the body's own
    state dict, with or without a ``backbone.body.`` / ``model.backbone.body.`` prefix.
    """
    state = _read_state_dict(path)
    for prefix in ("model.backbone.body.", "backbone.body."):
        _strip_prefix(state, prefix)
    for k in [k for k in state if k.startswith(("fc.", "classifier."))]:
        del state[k]
    _strip_prefix(state, "features.")
    body = model.backbone.body
    try:
        missing, unexpected = body.load_state_dict(state, strict=False)
    except RuntimeError as err:
        raise ValueError(f"{path}: not a backbone state dict for this backbone: {err}") from None
    if missing or unexpected:
        raise ValueError(
            f"{path}: not a backbone state dict for this backbone: missing {missing[:5]}, unexpected {unexpected[:5]}")
