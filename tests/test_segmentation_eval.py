"""COCO AP of detections against ground truth, split into static and moving objects."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from opa.data.coco import CocoInstances, ground_truth_coco
from opa.data.store import Store, encode_mask
from opa.segmenter.ap import coco_ap, detections_to_coco, evaluate_detector, mean_ap


def _square(size, x0, y0, x1, y1):
    m = np.zeros((size, size), bool)
    m[y0:y1, x0:x1] = True
    return m


def _gt(size=64):
    a, b = _square(size, 5, 5, 25, 25), _square(size, 35, 30, 60, 55)
    anns = [
        {"id": 1, "image_id": 1, "category_id": 1, "segmentation": encode_mask(a), "area": int(a.sum()),
         "bbox": [5, 5, 20, 20], "iscrowd": 0, "moving": False},
        {"id": 2, "image_id": 1, "category_id": 1, "segmentation": encode_mask(b), "area": int(b.sum()),
         "bbox": [35, 30, 25, 25], "iscrowd": 0, "moving": True},
    ]
    images = [{"id": 1, "file_name": "x.png", "width": size, "height": size}]
    return {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "object"}]}, a


def test_ap_known_answer_one_of_two_objects_found():
    gt, a = _gt()
    hit = [{"image_id": 1, "category_id": 1, "score": 0.9, "bbox": [5, 5, 20, 20], "segmentation": encode_mask(a)}]
    r = coco_ap(gt, hit)
    assert r["all"]["objects"] == 2 and r["static"]["objects"] == 1 and r["moving"]["objects"] == 1
    # One of two found, at full precision: AP50 = 0.5 over all; the static one found, the moving one not.
    assert r["all"]["box"]["AP50"] == pytest.approx(0.5, abs=0.01)
    assert r["all"]["mask"]["AP50"] == pytest.approx(0.5, abs=0.01)
    assert r["static"]["mask"]["AP50"] == pytest.approx(1.0)
    assert r["moving"]["mask"]["AP50"] == pytest.approx(0.0)
    assert mean_ap(r) == pytest.approx(0.5, abs=0.01)


def test_false_positive_lowers_precision():
    gt, a = _gt()
    dets = [
        {"image_id": 1, "category_id": 1, "score": 0.95, "bbox": [40, 0, 10, 10],
         "segmentation": encode_mask(_square(64, 40, 0, 50, 10))},
        {"image_id": 1, "category_id": 1, "score": 0.9, "bbox": [5, 5, 20, 20], "segmentation": encode_mask(a)},
    ]
    r = coco_ap(gt, dets)
    assert r["static"]["mask"]["AP50"] == pytest.approx(0.5, abs=0.01)  # the hit ranks below a miss


def test_detections_pasted_at_stored_resolution():
    # A detection at model resolution 32 of a box covering the top-left quarter,
    # evaluated on 64 px frames: box doubled, mask pasted to fill it.
    det = SimpleNamespace(boxes=torch.tensor([[0.0, 0.0, 16.0, 16.0]]), scores=torch.tensor([0.8]),
                          masks=torch.ones(1, 28, 28))
    (res,) = detections_to_coco([det], [7], size=32, height=64, width=64)
    assert res["image_id"] == 7 and res["bbox"] == [0.0, 0.0, 32.0, 32.0]
    from opa.data.store import decode_mask

    m = decode_mask(res["segmentation"])
    assert m.shape == (64, 64) and m[:30, :30].all() and not m[34:, :].any()


def test_ground_truth_coco_of_simulated_split(tiny_sim):
    gt = ground_truth_coco(tiny_sim, "train", every=3)
    st = Store(tiny_sim)
    recs = st.videos("train")
    assert len(gt["images"]) == sum(len(range(0, r.num_frames, 3)) for r in recs)
    assert all((tiny_sim / im["file_name"]).is_file() for im in gt["images"])
    assert {a["moving"] for a in gt["annotations"]} == {True, False}  # falling tops, resting bases
    ds = CocoInstances(tiny_sim, _write(tiny_sim, gt, "gt_train.json"), size=32)
    image, target = ds[0]
    assert image.shape == (3, 32, 32)
    assert target["masks"].shape[1:] == (32, 32) and target["boxes"].shape[1] == 4


def _write(root, data, name):
    from opa.io import atomic_write_json

    return atomic_write_json(root / "labels" / name, data)


def test_perfect_detector_scores_one(tiny_sim):
    gt = ground_truth_coco(tiny_sim, "test", every=4)
    by_image = {}
    for a in gt["annotations"]:
        by_image.setdefault(a["image_id"], []).append(a)
    order = iter([im["id"] for im in gt["images"]])

    def oracle(images):
        from opa.data.store import decode_mask
        import torch.nn.functional as F

        out = []
        for _ in range(len(images)):
            anns = by_image.get(next(order), [])
            boxes = torch.tensor([[a["bbox"][0], a["bbox"][1], a["bbox"][0] + a["bbox"][2], a["bbox"][1] + a["bbox"][3]]
                                  for a in anns], dtype=torch.float32).reshape(-1, 4) / 2  # 64 px -> 32 px model
            crops = []
            for a, b in zip(anns, boxes * 2):
                m = torch.from_numpy(decode_mask(a["segmentation"])).float()
                x0, y0, x1, y1 = b.int().tolist()
                crops.append(F.interpolate(m[y0:y1, x0:x1][None, None], size=(28, 28), mode="bilinear")[0, 0])
            masks = torch.stack(crops) if crops else torch.zeros(0, 28, 28)
            out.append(SimpleNamespace(boxes=boxes, scores=torch.ones(len(anns)), masks=masks))
        return out

    r = evaluate_detector(oracle, tiny_sim, gt, size=32, batch_size=3, progress=False)
    assert r["all"]["box"]["AP50"] > 0.95 and r["all"]["mask"]["AP50"] > 0.9


def test_motion_recall_counts_the_motion_masks_found_at_each_score(tmp_path):
    """opa pretrain-seg's annotation-free score: a motion mask counts as found at score s when a detection
    scoring at least s overlaps it (mask IoU >= 0.5); a frame without motion masks counts for nothing."""
    from opa.segmenter.ap import motion_recall
    from opa.io import write_image

    a, b = _square(64, 4, 4, 28, 28), _square(64, 36, 36, 60, 60)
    for name in ("f0.png", "f1.png"):
        write_image(tmp_path / name, np.zeros((64, 64, 3), np.uint8))
    labels = {"images": [{"id": 1, "file_name": "f0.png", "width": 64, "height": 64},
                         {"id": 2, "file_name": "f1.png", "width": 64, "height": 64}],
              "annotations": [{"id": k, "image_id": 1, "category_id": 1, "segmentation": encode_mask(m),
                               "area": int(m.sum()), "bbox": [0, 0, 1, 1], "iscrowd": 0} for k, m in ((1, a), (2, b))]}
    # a found at 0.85, b only at 0.6, and a confident detection of nothing the flow marked.
    det = SimpleNamespace(boxes=torch.tensor([[4.0, 4.0, 28.0, 28.0], [36.0, 36.0, 60.0, 60.0], [0.0, 40.0, 20.0, 60.0]]),
                          scores=torch.tensor([0.85, 0.6, 0.99]), masks=torch.ones(3, 28, 28))
    seen = []

    def detect(images):
        seen.append(len(images))
        return [det for _ in images]

    r = motion_recall(detect, tmp_path, labels, size=64, scores=(0.5, 0.8, 0.9))
    assert seen == [1]  # only the frame with motion masks is run
    assert r["frames"] == 1 and r["masks"] == 2
    assert r["recall"] == {"0.5": 1.0, "0.8": 0.5, "0.9": 0.0}
