"""Separating touching movers (opa.motion.split, ``opa pseudo-label --split motion``)."""
from __future__ import annotations

import numpy as np
import pytest

from opa.motion.split import SplitConfig, split_moving
from opa.motion.hulls import frame_hulls, hulls_from_flow, rasterize_hull
from opa.motion.pseudo_labels import PseudoLabelConfig, label_dataset
from opa.motion.quality import format_quality
from opa.io import read_json

SIZE = 112
MIN_AREA = 200


def box(x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    m = np.zeros((SIZE, SIZE), bool)
    m[y0:y1, x0:x1] = True
    return m


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def floor(seed: int = 0) -> np.ndarray:
    """A grey floor with mild noise, as plain blocks stand on."""
    rng = np.random.default_rng(seed)
    return np.clip(rng.normal(128, 4, (SIZE, SIZE, 3)), 0, 255).astype(np.uint8)


def paint(img: np.ndarray, mask: np.ndarray, rgb: tuple[int, int, int]) -> np.ndarray:
    img = img.copy()
    img[mask] = rgb
    return img


def flow_of(*parts: tuple[np.ndarray, float, float]) -> np.ndarray:
    f = np.zeros((SIZE, SIZE, 2), np.float32)
    for m, dx, dy in parts:
        f[m] = (dx, dy)
    return f


def moving_of(f: np.ndarray) -> np.ndarray:
    return np.hypot(f[..., 0], f[..., 1]) > 1.12


def best_ious(masks: list[np.ndarray], objects: list[np.ndarray]) -> list[float]:
    return [max(iou(m, o) for m in masks) for o in objects]


def test_touching_blocks_moving_together_are_two_masks_by_colour():
    red, blue = box(30, 40, 55, 70), box(55, 40, 80, 70)
    frame = paint(paint(floor(), red, (200, 40, 40)), blue, (40, 60, 200))
    f = flow_of((red | blue, 3.0, 2.0))  # one rigid motion: the flow alone cannot tell them apart
    assert len(hulls_from_flow(f, 1.12, MIN_AREA)) == 1  # the paper's rule: one mask over both
    masks = split_moving(moving_of(f), f, frame, SplitConfig(), MIN_AREA)
    assert len(masks) == 2 and min(best_ious(masks, [red, blue])) > 0.8


def test_a_plain_block_whose_flow_is_only_at_its_edges_is_filled_in():
    block = box(30, 30, 70, 60)
    frame = paint(floor(), block, (60, 180, 60))
    # Plain interior: flow finds motion only on the leading and trailing edges, two separate components.
    f = flow_of((box(30, 30, 38, 60), 3.0, 0.0), (box(62, 30, 70, 60), 3.0, 0.0))
    assert len(hulls_from_flow(f, 1.12, 100)) == 2
    masks = split_moving(moving_of(f), f, frame, SplitConfig(), 100)
    assert len(masks) == 1 and iou(masks[0], block) > 0.9  # one region under both components: one mask


def test_lit_and_shaded_faces_of_one_block_stay_one_mask():
    lit, shaded = box(30, 30, 50, 70), box(50, 30, 70, 70)
    frame = paint(paint(floor(), lit, (220, 200, 60)), shaded, (110, 100, 30))  # same chromaticity, half as bright
    f = flow_of((lit | shaded, 3.0, 0.0))
    masks = split_moving(moving_of(f), f, frame, SplitConfig(), MIN_AREA)
    assert len(masks) == 1 and iou(masks[0], lit | shaded) > 0.9


def test_a_still_block_touching_a_mover_is_not_a_mask():
    mover, still = box(30, 40, 55, 70), box(55, 40, 80, 70)
    frame = paint(paint(floor(), mover, (200, 40, 40)), still, (40, 60, 200))
    f = flow_of((mover, 3.0, 0.0), (box(55, 40, 58, 70), 3.0, 0.0))  # flow smeared 3 px onto the still one
    masks = split_moving(moving_of(f), f, frame, SplitConfig(), MIN_AREA)
    assert len(masks) == 1 and iou(masks[0], mover) > 0.8


def test_affine_cue_splits_by_motion_and_keeps_one_rigid_motion_whole():
    left, right = box(30, 40, 55, 70), box(55, 40, 80, 70)
    frame = floor()
    cfg = SplitConfig(cue="affine")
    apart = flow_of((left, 3.0, 0.0), (right, -3.0, 2.0))
    masks = split_moving(moving_of(apart), apart, frame, cfg, MIN_AREA)
    assert len(masks) == 2 and min(best_ious(masks, [left, right])) > 0.8
    # A rotation about the block's centre is one affine motion: not split, although its flow varies.
    both = left | right
    ys, xs = np.mgrid[0:SIZE, 0:SIZE]
    rot = np.stack([-(ys - 55.0) * 0.15, (xs - 55.0) * 0.15], axis=-1).astype(np.float32)
    rot[~both] = 0
    masks = split_moving(moving_of(rot), rot, frame, cfg, MIN_AREA)
    assert len(masks) == 1 and iou(masks[0], both & moving_of(rot)) > 0.95


def test_split_settings_are_checked():
    with pytest.raises(ValueError, match="cue"):
        SplitConfig(cue="edges")
    with pytest.raises(ValueError, match="cover"):
        SplitConfig(cover=2.0)
    with pytest.raises(ValueError, match="split must be none or motion"):
        PseudoLabelConfig(split="colour")


def write_pair_video(root, name: str, split: str, n: int = 5) -> None:
    """Two touching plain blocks sliding right together, with ground truth."""
    from opa.data import store
    frames, gt_frames = [], []
    for t in range(n):
        x = 20 + 4 * t
        a, b = box(x, 40, x + 25, 70), box(x + 25, 40, x + 50, 70)
        frames.append(paint(paint(floor(), a, (200, 40, 40)), b, (40, 60, 200)))
        gt_frames.append([{"id": k, "visible": True, "mask": store.encode_mask(m), "box": store.mask_box(m),
                           "center": [float(np.nonzero(m)[1].mean()), float(np.nonzero(m)[0].mean())]}
                          for k, m in ((1, a), (2, b))])
    store.write_video(root, name, frames, {"split": split, "source": "test"},
                      {"objects": [{"id": 1}, {"id": 2}], "frames": gt_frames})


def test_label_dataset_splits_touching_movers_and_reports_both_rules(tmp_path):
    from opa.data import store
    write_pair_video(tmp_path, "pair", "train")
    store.write_manifest(tmp_path, source="test")
    out = label_dataset(tmp_path, PseudoLabelConfig(splits=["train"]), log=lambda m: None)
    q = out["quality"]["train"]
    assert q["rule"] == "motion" and q["moved"]["precision"] == 1.0 and q["moved"]["recall"] == 1.0
    assert q["paper_rule"]["moved"]["recall"] == 0.0  # one mask over both blocks matches neither
    coco = read_json(tmp_path / "labels" / "pseudo_train.json")
    assert len(coco["annotations"]) == 2 * 4 and coco["info"]["rule"]["split"] == "motion"
    table = format_quality(out["quality"])
    assert "train (motion)" in table and "train (none)" in table

    # --split none is the paper's rule exactly, and scores it once.
    paper = label_dataset(tmp_path, PseudoLabelConfig(splits=["train"], split="none"), log=lambda m: None)
    assert "paper_rule" not in paper["quality"]["train"]
    assert paper["quality"]["train"]["moved"] == q["paper_rule"]["moved"]
    assert len(read_json(tmp_path / "labels" / "pseudo_train.json")["annotations"]) == 4


def test_frame_hulls_with_split_none_are_the_paper_rule():
    red, blue = box(30, 40, 55, 70), box(55, 40, 80, 70)
    frame = paint(paint(floor(), red, (200, 40, 40)), blue, (40, 60, 200))
    f = flow_of((red | blue, 3.0, 2.0))
    cfg = PseudoLabelConfig(split="none")
    got = [rasterize_hull(h, SIZE, SIZE) for h in frame_hulls(f, frame, cfg)]
    want = [rasterize_hull(h, SIZE, SIZE) for h in hulls_from_flow(f, cfg.threshold_px, cfg.min_area_px)]
    assert len(got) == len(want) == 1 and (got[0] == want[0]).all()
