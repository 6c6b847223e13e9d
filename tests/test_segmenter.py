"""The instance segmenter: interface shapes, the detection fallback, gradients, losses, weights.

All with the smallest model (ResNet-18-FPN, random init, 64 px) so that the file runs in
well under a minute on two CPU cores; nothing here reads or downloads real weights.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
import torchvision

from opa import config as config_lib
from opa.segmenter.model import Detections, Segmenter, SegmenterConfig, build_segmenter

SIZE = 64
# Few proposals and RoIs keep the steps cheap; the mask head over the positive RoIs is
# most of a training step's cost at this image size.
TINY = dict(backbone="resnet18", init="none", image_size=SIZE, proposals_train=200, proposals_detect=100,
            rois_per_image=32)


def tiny_segmenter(seed: int = 0, **overrides) -> Segmenter:
    torch.manual_seed(seed)
    return build_segmenter(SegmenterConfig(**{**TINY, **overrides}))


def squares_scene() -> tuple[torch.Tensor, list[dict[str, torch.Tensor]]]:
    """Two grey 64 px images with two coloured squares each, and their boxes and masks."""
    images = torch.full((2, 3, SIZE, SIZE), 0.5)
    squares = [
        [(8, 8, 28, 28, (1.0, 0.0, 0.0)), (36, 30, 58, 52, (0.0, 0.0, 1.0))],
        [(20, 6, 44, 30, (0.0, 1.0, 0.0)), (10, 40, 26, 58, (1.0, 1.0, 0.0))],
    ]
    targets = []
    for i, image_squares in enumerate(squares):
        masks = torch.zeros(len(image_squares), SIZE, SIZE, dtype=torch.uint8)
        for j, (x0, y0, x1, y1, colour) in enumerate(image_squares):
            images[i, :, y0:y1, x0:x1] = torch.tensor(colour)[:, None, None]
            masks[j, y0:y1, x0:x1] = 1
        boxes = torch.tensor([s[:4] for s in image_squares], dtype=torch.float32)
        targets.append({"boxes": boxes, "masks": masks})
    return images, targets


def empty_target() -> dict[str, torch.Tensor]:
    return {"boxes": torch.zeros(0, 4), "masks": torch.zeros(0, SIZE, SIZE, dtype=torch.uint8)}


def check_detections(dets: list[Detections], n_images: int, size: int = SIZE) -> None:
    assert len(dets) == n_images
    for d in dets:
        n = len(d)
        assert n >= 1
        assert d.boxes.shape == (n, 4) and d.scores.shape == (n,)
        assert d.masks.shape == (n, 28, 28) and d.features.shape == (n, 256, 14, 14)
        assert 0.0 <= d.masks.min() and d.masks.max() <= 1.0
        assert 0.0 <= d.scores.min() and d.scores.max() <= 1.0
        assert (d.boxes >= 0).all() and (d.boxes <= size).all()
        assert (d.boxes[:, 2:] >= d.boxes[:, :2]).all()


def backbone_weight(seg: Segmenter) -> torch.Tensor:
    return seg.model.backbone.body.layer1[0].conv1.weight


# ---- interface ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def seg() -> Segmenter:
    return tiny_segmenter()


def test_untrained_model_detects_at_least_one_object_per_image(seg):
    images, _ = squares_scene()
    seg.eval()
    with torch.no_grad():
        check_detections(seg.detect(images), 2)
    seg.train()  # train mode needs no targets either
    with torch.no_grad():
        check_detections(seg.detect(images), 2)
    assert len(seg.detect(images)[0]) <= seg.cfg.detections_per_image


def test_fallback_when_no_score_passes_a_threshold():
    # No softmax score exceeds 1.0: detections come from the RPN's boxes, scored by the box head.
    seg = tiny_segmenter(score_thresholds=(1.0,)).eval()
    images, _ = squares_scene()
    with torch.no_grad():
        check_detections(seg.detect(images), 2)
    # Without proposals either (impossible with finite outputs): one whole-image box, score 0, where
    # max_area lets a box cover the image; else none (the whole image is background).
    empty = torch.zeros(0, 4)
    boxes, scores = tiny_segmenter(max_area=1.0)._select(empty, torch.zeros(0), empty, (SIZE, SIZE))
    assert boxes.tolist() == [[0.0, 0.0, SIZE, SIZE]] and scores.tolist() == [0.0]
    boxes, scores = seg._select(empty, torch.zeros(0), empty, (SIZE, SIZE))
    assert boxes.shape == (0, 4) and scores.shape == (0,)


# ---- background is not an object ---------------------------------------------------------------

WHOLE = [0.0, 0.0, float(SIZE), float(SIZE)]
SMALL = [8.0, 8.0, 24.0, 24.0]  # 6% of the image


def raw_boxes(seg: Segmenter, monkeypatch, rows: list[list[float]]) -> None:
    """The RPN proposes ``rows`` in every image and the box head keeps them as they are (no regression)."""
    monkeypatch.setattr(seg, "_propose", lambda enc, with_losses: ([torch.tensor(rows)] * len(enc.original_sizes), {}))
    monkeypatch.setattr(seg.model.roi_heads.box_coder, "decode",
                        lambda codes, boxes: torch.cat(boxes)[:, None].expand(-1, 2, 4))


def test_detections_larger_than_max_area_are_background(monkeypatch):
    images, _ = squares_scene()
    for max_area, want in [(0.5, [SMALL]), (1.0, [WHOLE, SMALL])]:
        # Every score passes, so what is kept depends on max_area alone.
        seg = tiny_segmenter(max_area=max_area, score_thresholds=(0.0,)).eval()
        raw_boxes(seg, monkeypatch, [WHOLE] * 3 + [SMALL] * 3)
        with torch.no_grad():
            dets = seg.detect(images)
        for d in dets:
            assert sorted(d.boxes.tolist()) == sorted(want)
            assert d.masks.shape == (len(want), 28, 28) and d.features.shape == (len(want), 256, 14, 14)


def test_an_image_of_background_alone_has_no_detection_and_opa_copies_it(monkeypatch):
    from opa.model.config import GeneratorConfig, ModelConfig
    from opa.model.entities import select_entities
    from opa.model.opa import OPA

    images, _ = squares_scene()
    seg = tiny_segmenter().eval()
    raw_boxes(seg, monkeypatch, [WHOLE, [0.0, 0.0, 60.0, 50.0]])  # both over half the image
    with torch.no_grad():
        dets = seg.detect(images)
    for d in dets:
        assert d.boxes.shape == (0, 4) and d.scores.shape == (0,)
        assert d.masks.shape == (0, 28, 28) and d.features.shape == (0, 256, 14, 14)
    assert not select_entities(dets, 3, SIZE, 14).valid.any()

    # Downstream: OPA's entities are all invalid, so G copies the input frame, and training's losses are finite.
    torch.manual_seed(0)
    model = OPA(ModelConfig(segmenter=SegmenterConfig(**TINY), entities=2, copy_from="input",
                            generator=GeneratorConfig(refine_background=False)), load_init=False).eval()
    raw_boxes(model.segmenter, monkeypatch, [WHOLE])
    frames = images[:, None].expand(-1, 3, -1, -1, -1)
    with torch.no_grad():
        out = model.rollout(images, 2)
        terms, _ = model.losses(frames)
    assert torch.equal(out[0]["I_hat"], images)
    assert all(torch.isfinite(v).all() for v in terms.values())


def test_max_area_outside_0_1_is_an_error():
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="max_area"):
            SegmenterConfig(max_area=bad)


def test_patches_at_given_boxes_match_detect(seg):
    seg.eval()
    images, targets = squares_scene()
    boxes = [t["boxes"] for t in targets]
    with torch.no_grad():
        f, m = seg.patches(images, boxes)
        assert f.shape == (4, 256, 14, 14) and m.shape == (4, 28, 28)
        assert 0.0 <= m.min() and m.max() <= 1.0
        f0, m0 = seg.patches(images, [boxes[0], torch.zeros(0, 4)])  # an image may have no boxes
        assert f0.shape == (2, 256, 14, 14) and m0.shape == (2, 28, 28)
        # The same boxes give the same patches through detect() and patches().
        dets = seg.detect(images)
        f1, m1 = seg.patches(images, [d.boxes for d in dets])
    assert torch.allclose(f1, torch.cat([d.features for d in dets]), atol=1e-5)
    assert torch.allclose(m1, torch.cat([d.masks for d in dets]), atol=1e-5)


def test_images_of_another_size_are_resized_and_boxes_mapped_back(seg):
    seg.eval()
    big = torch.nn.functional.interpolate(squares_scene()[0], size=(96, 96), mode="bilinear")
    # What the model sees: the same images resized to image_size (64), as its transform does.
    small = torch.nn.functional.interpolate(big, scale_factor=SIZE / 96, mode="bilinear",
                                            recompute_scale_factor=True, align_corners=False)
    box96 = torch.tensor([[12.0, 12.0, 42.0, 42.0]])
    with torch.no_grad():
        dets = seg.detect(big)
        check_detections(dets, 2, size=96)
        f96, m96 = seg.patches(big, [box96, box96])
        f64, m64 = seg.patches(small, [box96 * SIZE / 96] * 2)
        # Detected boxes are in 96 px coordinates: feeding them back gives their patches.
        f_back, _ = seg.patches(big, [d.boxes for d in dets])
    assert torch.allclose(f96, f64, atol=1e-4) and torch.allclose(m96, m64, atol=1e-4)
    assert torch.allclose(f_back, torch.cat([d.features for d in dets]), atol=1e-5)


def test_detect_size_detects_on_a_larger_copy_and_trains_at_image_size():
    """detect_size: detections and patches as a segmenter of that image_size gives them, boxes in the input's
    pixels; the losses as without it."""
    images, targets = squares_scene()
    scaled = tiny_segmenter(detect_size=96).eval()
    at96, plain = tiny_segmenter(image_size=96).eval(), tiny_segmenter().eval()
    for other in (at96, plain):
        other.load_state_dict(scaled.state_dict())
    with torch.no_grad():
        dets, want = scaled.detect(images), at96.detect(images)
        check_detections(dets, 2)
        for d, w in zip(dets, want):
            assert torch.allclose(d.boxes, w.boxes, atol=1e-4) and torch.allclose(d.features, w.features, atol=1e-5)
        assert not torch.allclose(dets[0].features[0], plain.detect(images)[0].features[0], atol=1e-3)
        f, _ = scaled.patches(images, [t["boxes"] for t in targets])
        assert torch.allclose(f, at96.patches(images, [t["boxes"] for t in targets])[0], atol=1e-5)
    losses = []
    for s in (scaled, plain):
        torch.manual_seed(0)
        losses.append(s.losses(images, targets)["L_seg"].item())
    assert losses[0] == pytest.approx(losses[1], rel=1e-5)
    with pytest.raises(ValueError, match="detect_size"):
        SegmenterConfig(**{**TINY, "detect_size": 16})


def test_bad_inputs_are_clear_errors(seg):
    with pytest.raises(ValueError, match="RGB"):
        seg.detect(torch.rand(2, 1, SIZE, SIZE))
    with pytest.raises(ValueError, match="float"):
        seg.detect(torch.zeros(1, 3, SIZE, SIZE, dtype=torch.uint8))
    images, targets = squares_scene()
    with pytest.raises(ValueError, match="x1 > x0"):
        seg.losses(images, [{"boxes": torch.tensor([[5.0, 5.0, 5.0, 9.0]]),
                             "masks": torch.zeros(1, SIZE, SIZE)}, targets[1]])
    with pytest.raises(ValueError, match="masks must be"):
        seg.losses(images, [{"boxes": targets[0]["boxes"], "masks": torch.zeros(2, 32, 32)}, targets[1]])


# ---- gradients --------------------------------------------------------------------------------


@pytest.mark.parametrize("part", ["features", "masks"])
def test_gradients_flow_from_detections_to_the_backbone(part):
    seg = tiny_segmenter().train()
    images, _ = squares_scene()
    dets = seg.detect(images)
    torch.stack([getattr(d, part).sum() for d in dets]).sum().backward()
    grad = backbone_weight(seg).grad
    assert grad is not None and grad.abs().sum() > 0


@pytest.mark.parametrize("part", [0, 1])
def test_gradients_flow_from_patches_to_the_backbone(part):
    seg = tiny_segmenter().eval()  # eval mode must not cut the graph either
    images, targets = squares_scene()
    seg.patches(images, [t["boxes"] for t in targets])[part].sum().backward()
    grad = backbone_weight(seg).grad
    assert grad is not None and grad.abs().sum() > 0


# ---- losses -----------------------------------------------------------------------------------

KEYS = {"L_cls", "L_box", "L_mask", "L_obj", "L_reg", "L_seg"}


def check_losses(losses: dict[str, torch.Tensor]) -> None:
    assert set(losses) == KEYS
    assert all(v.dim() == 0 and torch.isfinite(v) for v in losses.values())
    parts = sum(losses[k] for k in KEYS - {"L_seg"})
    assert torch.allclose(losses["L_seg"], parts)


def test_losses_named_as_the_paper_and_images_without_objects(seg):
    seg.train()
    images, targets = squares_scene()
    check_losses(seg.losses(images, targets))
    check_losses(seg.losses(images, [targets[0], empty_target()]))
    without = seg.losses(images, [empty_target(), empty_target()])
    check_losses(without)
    assert without["L_mask"] == 0 and without["L_box"] == 0 and without["L_reg"] == 0
    seg.eval()  # losses do not depend on the mode (validation losses)
    check_losses(seg.losses(images, targets))


def test_detect_and_losses_share_one_pass(seg):
    seg.train()
    images, targets = squares_scene()
    dets, losses = seg.detect_and_losses(images, [targets[0], empty_target()])
    check_detections(dets, 2)
    check_losses(losses)
    (losses["L_seg"] + dets[0].features.mean()).backward()


def test_losses_decrease_on_a_tiny_set():
    seg = tiny_segmenter(seed=1).train()
    images, targets = squares_scene()
    opt = torch.optim.Adam([p for p in seg.parameters() if p.requires_grad], lr=3e-4)
    history = []
    for _ in range(8):
        losses = seg.losses(images, targets)
        opt.zero_grad()
        losses["L_seg"].backward()
        opt.step()
        history.append(losses["L_seg"].item())
    assert min(history[-2:]) < 0.7 * history[0], history


# ---- config and weights -----------------------------------------------------------------------


def test_config_loads_through_the_config_system():
    cfg = config_lib.load(SegmenterConfig, overrides=["anchor_sizes=[4,8,16,32,64]", "score_thresholds=[0.5,0.0]"])
    assert cfg.anchor_sizes == (4, 8, 16, 32, 64) and cfg.score_thresholds == (0.5, 0.0)
    with pytest.raises(config_lib.ConfigError):
        config_lib.load(SegmenterConfig, overrides=["score_thresholds=[0.0,0.5]"])  # must decrease
    with pytest.raises(config_lib.ConfigError):
        config_lib.load(SegmenterConfig, overrides=["anchor_sizes=[8,16]"])  # one per FPN level


@pytest.fixture()
def empty_torch_home(tmp_path, monkeypatch) -> Path:
    """torchvision's cache pointed at an empty folder, restored afterwards."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setattr(torch.hub, "_hub_dir", getattr(torch.hub, "_hub_dir", None))  # undo set_dir afterwards
    torch.hub.set_dir(str(tmp_path / "hub"))
    return tmp_path / "hub" / "checkpoints"


def test_a_random_backbone_without_batch_statistics_computes_the_same_in_training_and_test():
    # norm affine: no BatchNorm, no running statistics, so a batch of four 112 px frames normalises nothing
    # differently at test time than it trained; the network still learns through the norm's parameters.
    seg = tiny_segmenter(norm="affine")
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in seg.modules())
    assert not any(k.endswith(("running_mean", "running_var")) for k in seg.state_dict())
    images, targets = squares_scene()
    seg.eval()
    features = seg.model.backbone(images)
    seg.train()
    assert all(torch.equal(features[k], v) for k, v in seg.model.backbone(images).items())
    seg.losses(images, targets)["L_seg"].backward()
    norms = [m for m in seg.model.backbone.body.modules() if type(m).__name__ == "_Affine"]
    assert norms and all(m.weight.grad is not None and m.weight.grad.abs().sum() > 0 for m in norms[:3])


def test_a_norm_other_than_batchnorm_under_pretrained_weights_is_refused():
    with pytest.raises(ValueError, match="init none"):
        SegmenterConfig(init="imagenet", norm="affine")


def test_coco_init_needs_resnet50():
    with pytest.raises(ValueError, match="resnet50"):
        build_segmenter(SegmenterConfig(backbone="resnet18", init="coco"))


def test_weights_with_init_none_is_an_error():
    with pytest.raises(ValueError, match="init 'none'"):
        build_segmenter(SegmenterConfig(init="none", weights="some.pth"))


@pytest.mark.parametrize("backbone,init,file", [
    ("resnet50", "coco", "maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth"),
    ("resnet18", "imagenet", "resnet18-f37072fd.pth"),
])
def test_missing_cached_weights_name_the_path(empty_torch_home, backbone, init, file):
    with pytest.raises(FileNotFoundError) as err:
        build_segmenter(SegmenterConfig(backbone=backbone, init=init))
    message = str(err.value)
    assert str(empty_torch_home / file) in message and "\n" not in message
    assert "download.pytorch.org" in message  # says where to get it
    assert not any(empty_torch_home.parent.rglob("*.pth"))  # and nothing was downloaded


def test_missing_weights_file_names_the_path(tmp_path):
    missing = tmp_path / "nope.pth"
    with pytest.raises(FileNotFoundError, match=str(missing)):
        build_segmenter(SegmenterConfig(init="imagenet", weights=str(missing)))


def test_coco_init_loads_a_full_state_dict(tmp_path):
    torch.manual_seed(0)
    source = build_segmenter(SegmenterConfig(backbone="resnet50", init="none"))
    path = tmp_path / "maskrcnn.pth"
    torch.save(source.state_dict(), path)
    loaded = build_segmenter(SegmenterConfig(backbone="resnet50", init="coco", weights=str(path)))
    ref = source.state_dict()
    for name, value in loaded.state_dict().items():
        assert torch.equal(value, ref[name]), name
    assert all(m.eps == 0.0 for m in loaded.modules() if isinstance(m, torchvision.ops.FrozenBatchNorm2d))

    # A COCO-shaped file (91 classes): the class-specific layers are re-initialised for 2.
    state = source.model.state_dict()
    for prefix, shape in [("roi_heads.box_predictor.cls_score.", (91, 1024)),
                          ("roi_heads.box_predictor.bbox_pred.", (91 * 4, 1024)),
                          ("roi_heads.mask_predictor.mask_fcn_logits.", (91, 256, 1, 1))]:
        state[prefix + "weight"] = torch.randn(shape)
        state[prefix + "bias"] = torch.randn(shape[0])
    torch.save(state, path)
    coco = build_segmenter(SegmenterConfig(backbone="resnet50", init="coco", weights=str(path)))
    assert coco.model.roi_heads.box_predictor.cls_score.weight.shape == (2, 1024)
    assert coco.model.roi_heads.mask_predictor.mask_fcn_logits.weight.shape == (2, 256, 1, 1)
    assert torch.equal(coco.model.backbone.body.conv1.weight, source.model.backbone.body.conv1.weight)
    assert torch.equal(coco.model.roi_heads.mask_head[0][0].weight, source.model.roi_heads.mask_head[0][0].weight)

    # Something else is refused rather than half-loaded.
    torch.save({"conv1.weight": torch.zeros(3)}, path)
    with pytest.raises(ValueError, match="not a Mask R-CNN"):
        build_segmenter(SegmenterConfig(backbone="resnet50", init="coco", weights=str(path)))


def test_imagenet_init_loads_a_backbone_state_dict(tmp_path):
    torch.manual_seed(0)
    classifier = torchvision.models.resnet18()  # the format of torchvision's ImageNet files (with fc)
    path = tmp_path / "resnet18.pth"
    torch.save(classifier.state_dict(), path)
    seg = build_segmenter(SegmenterConfig(**{**TINY, "init": "imagenet", "weights": str(path)}))
    body = seg.model.backbone.body
    assert torch.equal(body.conv1.weight, classifier.conv1.weight)
    assert torch.equal(body.layer3[1].conv2.weight, classifier.layer3[1].conv2.weight)
    assert torch.equal(body.bn1.running_var, classifier.bn1.running_var)
    # Pretrained: the bottom stages stay frozen (trainable_backbone_layers=3 leaves conv1, layer1).
    assert not body.conv1.weight.requires_grad and body.layer4[0].conv1.weight.requires_grad
    torch.save(torchvision.models.resnet50().state_dict(), path)
    with pytest.raises(ValueError, match="not a backbone state dict"):
        build_segmenter(SegmenterConfig(**{**TINY, "init": "imagenet", "weights": str(path)}))


def test_mobilenet_backbone_builds_and_detects():
    seg = tiny_segmenter(backbone="mobilenet_v3").eval()
    with torch.no_grad():
        check_detections(seg.detect(squares_scene()[0]), 2)
    assert dataclasses.asdict(seg.cfg)["backbone"] == "mobilenet_v3"
