"""Pseudo ground truth from motion: flow backends, the paper's rule, COCO output, quality, resume."""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from pycocotools.coco import COCO

# Loaded at collection, before any fixture renders with MuJoCo: importing triton (through torchvision's
# models and ops) after MuJoCo has made an EGL context segfaults the process (clashing LLVM copies).
from torchvision.models.optical_flow import raft_small  # noqa: E402

from opa import config as config_lib
from opa.data import store
from opa.motion.flow import FlowConfig, flow_fn
from opa.io import read_image, read_json
from opa.motion.hulls import hulls_from_flow, masks_from_flow, rasterize_hull, xywh
from opa.motion.pseudo_labels import PseudoLabelConfig, label_dataset
from opa.motion.quality import QualityTally, format_quality, match_masks, moved, quality_numbers, tally_frame

THR, MIN_AREA = 1.12, 200  # the paper's rule at 112 px


# ---------------------------------------------------------------- synthetic scenes


def texture(h: int, w: int, seed: int, lo: int = 40, hi: int = 215) -> np.ndarray:
    """Smooth random RGB texture: gradients everywhere, so flow is well defined."""
    rng = np.random.default_rng(seed)
    small = rng.uniform(lo, hi, (h // 3 + 2, w // 3 + 2, 3)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)[:h, :w].clip(0, 255).astype(np.uint8)


def square_mask(size: int, x: int, y: int, side: int) -> np.ndarray:
    m = np.zeros((size, size), bool)
    m[y:y + side, x:x + side] = True
    return m


def scene(size: int, squares: list[tuple[int, int, int]], seed: int = 0) -> np.ndarray:
    """A textured background with textured squares (x, y, side) pasted on; each square keeps its own texture."""
    img = texture(size, size, seed)
    for k, (x, y, side) in enumerate(squares):
        img[y:y + side, x:x + side] = texture(side, side, seed + 100 + k, 0, 255)
    return img


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def flow_field(size: int, regions: list[tuple[int, int, int, float]]) -> np.ndarray:
    """A synthetic flow field: squares (x, y, side) moving right by ``dx`` px, zero elsewhere."""
    f = np.zeros((size, size, 2), np.float32)
    for x, y, side, dx in regions:
        f[y:y + side, x:x + side, 0] = dx
    return f


# ---------------------------------------------------------------- the rule


# Box tolerance: DIS may give the leading edge up to the motion (4 px) of background about to be covered;
# Farneback's 9 px window smears motion a little further, on every side.
@pytest.mark.parametrize("cfg, tol", [(FlowConfig(backend="dis"), 5), (FlowConfig(backend="dis", dis_preset="medium"), 5),
                                      (FlowConfig(backend="farneback"), 6)], ids=["dis-fine", "dis-medium", "farneback"])
def test_moving_square_gives_one_mask_at_frame_t(cfg, tol):
    a = scene(112, [(30, 36, 40)])
    b = scene(112, [(34, 36, 40)])  # moved 4 px right; the background stays
    flow = flow_fn(cfg)(a, b)
    assert flow.shape == (112, 112, 2) and flow.dtype == np.float32
    inside = flow[40:72, 34:66]
    assert abs(float(np.median(inside[..., 0])) - 4) < 0.5 and abs(float(np.median(inside[..., 1]))) < 0.5
    masks = masks_from_flow(flow, THR, MIN_AREA)
    assert len(masks) == 1
    truth = square_mask(112, 30, 36, 40)
    assert mask_iou(masks[0], truth) > 0.7
    box = store.mask_box(masks[0])
    assert all(abs(p - q) <= tol for p, q in zip(box, [30, 36, 70, 76])), box


def test_sub_threshold_motion_gives_nothing():
    assert masks_from_flow(flow_field(112, [(20, 20, 50, 0.5)]), THR, MIN_AREA) == []
    assert len(masks_from_flow(flow_field(112, [(20, 20, 50, 1.5)]), THR, MIN_AREA)) == 1


def test_two_separate_squares_give_two_masks():
    masks = masks_from_flow(flow_field(112, [(5, 10, 25, 3.0), (70, 60, 30, -2.0)]), THR, MIN_AREA)
    assert len(masks) == 2
    truths = [square_mask(112, 5, 10, 25), square_mask(112, 70, 60, 30)]
    assert sorted(max(mask_iou(m, t) for m in masks) for t in truths) == [1.0, 1.0]


def test_components_under_min_area_are_dropped():
    f = flow_field(112, [(5, 5, 10, 3.0), (50, 50, 20, 3.0)])  # 100 px and 400 px
    assert len(masks_from_flow(f, THR, 200)) == 1
    assert len(masks_from_flow(f, THR, 50)) == 2
    assert len(masks_from_flow(flow_field(112, [(5, 5, 10, 3.0)]), THR, 100)) == 1  # exactly min_area survives
    cfg = PseudoLabelConfig(min_area=200 / 112**2)
    assert cfg.min_area_px == 200 and cfg.threshold_px == pytest.approx(1.12)


def test_mask_is_the_convex_hull_of_the_component():
    f = np.zeros((64, 64, 2), np.float32)
    f[10:40, 10:16, 0] = 3.0  # an L shape: its hull fills the corner
    f[34:40, 10:40, 0] = 3.0
    (mask,) = masks_from_flow(f, THR, 10)
    assert mask[20, 25] and not mask[12, 35]  # below the diagonal inside the hull; above it outside
    assert mask[10:40, 10:16].all() and mask[34:40, 10:40].all()


def test_connectivity_4_splits_diagonal_neighbours():
    f = np.zeros((40, 40, 2), np.float32)
    f[5:20, 5:20, 0] = 3.0
    f[20:35, 20:35, 0] = 3.0  # touches the first square at one corner only
    assert len(masks_from_flow(f, THR, 10, connectivity=8)) == 1
    assert len(masks_from_flow(f, THR, 10, connectivity=4)) == 2


def test_hulls_rasterise_at_the_stored_resolution():
    f = flow_field(112, [(20, 30, 40, 3.0)])
    (hull,) = hulls_from_flow(f, THR, MIN_AREA)
    same = rasterize_hull(hull, 112, 112)
    expected = np.zeros((112, 112), np.uint8)
    cv2.fillConvexPoly(expected, hull, 1)
    assert np.array_equal(same, expected.astype(bool))
    big = rasterize_hull(hull, 224, 224, (2.0, 2.0))
    assert mask_iou(big, square_mask(224, 40, 60, 80)) > 0.95
    wide = rasterize_hull(hull, 112, 224, (2.0, 1.0))  # non-square stored frames
    assert abs(xywh(wide)[0] - 40) <= 1 and abs(xywh(wide)[2] - 80) <= 2 and abs(xywh(wide)[3] - 40) <= 1


# ---------------------------------------------------------------- quality


def gt_obj(oid: int, mask: np.ndarray, center: tuple[float, float], quat=(1.0, 0.0, 0.0, 0.0)) -> dict:
    return {"id": oid, "visible": bool(mask.any()), "box": store.mask_box(mask), "mask": store.encode_mask(mask),
            "center": list(center), "position": None, "quaternion": list(quat)}


def test_quality_numbers_on_a_known_case():
    a, b = square_mask(112, 10, 10, 20), square_mask(112, 60, 60, 20)
    objs_t = [gt_obj(1, a, (20, 20)), gt_obj(2, b, (70, 70))]
    objs_t1 = [gt_obj(1, a, (25, 20)), gt_obj(2, b, (75, 70))]  # both moved 5 px
    pseudo = [a.copy(), square_mask(112, 80, 5, 15), square_mask(112, 5, 80, 15)]  # 1 of 3 matches
    tally = QualityTally()
    tally_frame(tally, pseudo, objs_t, objs_t1, PseudoLabelConfig(), 112, 112)
    q = quality_numbers(tally)
    assert q["precision"] == pytest.approx(1 / 3) and q["recall"] == pytest.approx(1 / 2)
    assert q["mean_iou"] == pytest.approx(1.0)
    assert q["moved"]["precision"] == pytest.approx(1 / 3) and q["moved"]["recall"] == pytest.approx(1 / 2)
    assert q["perfect_motion"]["precision"] == pytest.approx(1.0) and q["perfect_motion"]["recall"] == 1.0

    # Object 2 static now: matching it counts overall but not among moved objects.
    tally = QualityTally()
    still = [gt_obj(1, a, (20, 20)), gt_obj(2, b, (70, 70))]
    tally_frame(tally, [b.copy()], objs_t, still, PseudoLabelConfig(), 112, 112)
    q = quality_numbers(tally)
    assert q["precision"] == 1.0 and q["moved"]["gt_objects"] == 0 and q["moved"]["precision"] == 0.0
    assert q["moved"]["recall"] is None
    table = format_quality({"train": q, "val": None})
    assert "train" in table and "no videos with ground-truth masks" in table


def test_group_precision_credits_one_mask_over_objects_moving_together():
    squares = [square_mask(112, x, 10, 20) for x in (10, 30, 50)]  # three touching blocks falling together
    objs_t = [gt_obj(i, m, (10 * i, 20)) for i, m in enumerate(squares, start=1)]
    objs_t1 = [gt_obj(i, m, (10 * i, 25)) for i, m in enumerate(squares, start=1)]
    tally = QualityTally()
    tally_frame(tally, [np.logical_or.reduce(squares)], objs_t, objs_t1, PseudoLabelConfig(), 112, 112)
    q = quality_numbers(tally)
    assert q["moved"]["precision"] == 0.0 and q["moved"]["group_precision"] == 1.0


def test_match_is_one_to_one_and_needs_iou_half():
    a = square_mask(50, 0, 0, 20)
    shifted = square_mask(50, 8, 0, 20)  # IoU 12/28 < 0.5
    (only,) = match_masks([a, a.copy()], [a])  # two candidates, one object: one match
    assert only[1] == 0 and only[2] == 1.0
    assert match_masks([shifted], [a]) == []
    assert match_masks([], [a]) == [] and match_masks([a], []) == []


def test_moved_by_centre_or_rotation():
    o = {"center": [50.0, 50.0], "quaternion": [1.0, 0.0, 0.0, 0.0]}
    half = math.radians(10) / 2
    assert moved(o, {"center": [52.0, 50.0], "quaternion": o["quaternion"]}, (1, 1), 1.12)
    assert not moved(o, {"center": [50.5, 50.0], "quaternion": o["quaternion"]}, (1, 1), 1.12)
    assert not moved(o, {"center": [52.0, 50.0], "quaternion": o["quaternion"]}, (0.5, 0.5), 1.12)  # 1 px at model res
    tilted = [math.cos(half), math.sin(half), 0.0, 0.0]  # 10 degrees about x
    assert moved(o, {"center": [50.0, 50.0], "quaternion": tilted}, (1, 1), 1.12)
    small = [math.cos(math.radians(2) / 2), 0.0, 0.0, math.sin(math.radians(2) / 2)]
    assert not moved(o, {"center": [50.0, 50.0], "quaternion": small}, (1, 1), 1.12)
    assert not moved(o, {"center": [50.0, 50.0], "quaternion": None}, (1, 1), 1.12)


# ---------------------------------------------------------------- datasets


def write_square_video(root: Path, name: str, split: str, n: int = 6, step: int = 4, scale: int = 1,
                       with_gt: bool = True) -> None:
    """A square moving ``step`` px (at 112 px) right per frame beside a static square, with ground truth.

    Frames are 112 * ``scale`` px, the scene scaled with them.
    """
    size, k = 112 * scale, scale
    frames, gt_frames = [], []
    for t in range(n):
        x = 20 + step * t
        frames.append(cv2.resize(scene(112, [(x, 20, 36), (70, 70, 30)], seed=7), (size, size),
                                 interpolation=cv2.INTER_NEAREST))
        gt_frames.append([gt_obj(1, square_mask(size, k * x, k * 20, k * 36), (k * (x + 18), k * 38)),
                          gt_obj(2, square_mask(size, k * 70, k * 70, k * 30), (k * 85, k * 85))])
    gt = {"objects": [{"id": 1}, {"id": 2}], "frames": gt_frames} if with_gt else None
    store.write_video(root, name, frames, {"split": split, "source": "test"}, gt)


def test_label_dataset_with_a_known_answer(tmp_path):
    write_square_video(tmp_path, "square", "train")
    write_square_video(tmp_path, "still", "val", step=0)
    store.write_manifest(tmp_path, source="test")
    messages: list[str] = []
    out = label_dataset(tmp_path, PseudoLabelConfig(splits=["train", "val"]), log=messages.append, viz=2)

    coco = read_json(tmp_path / "labels" / "pseudo_train.json")
    assert len(coco["images"]) == 5 and len(coco["annotations"]) == 5  # one mask per frame with a successor
    q = out["quality"]["train"]
    assert q["precision"] == 1.0 and q["recall"] == 0.5 and q["moved"]["recall"] == 1.0 and q["mean_iou"] > 0.8
    assert read_json(tmp_path / "labels" / "quality_train.json")["precision"] == 1.0

    still = read_json(tmp_path / "labels" / "pseudo_val.json")
    assert len(still["images"]) == 5 and still["annotations"] == []  # images kept: background to learn
    assert sum("still" in m and "no motion" in m for m in messages) == 1
    assert out["quality"]["val"]["pseudo_masks"] == 0 and out["quality"]["val"]["moved"]["gt_objects"] == 0

    assert len(out["viz"]) == 2  # drawn only from frames with masks: the still video has none
    for p in out["viz"]:
        fig = read_image(p)
        assert fig.shape[1] > 4 * 112 and Path(p).parent == tmp_path / "labels" / "viz"
        assert "square" in Path(p).name


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # pycocotools 2.0 predates numpy 2
def test_coco_file_round_trips_through_pycocotools(tmp_path):
    write_square_video(tmp_path, "square", "test")
    store.write_manifest(tmp_path, source="test")
    label_dataset(tmp_path, PseudoLabelConfig(splits=["test"]), log=lambda m: None)
    path = tmp_path / "labels" / "pseudo_test.json"
    coco = COCO(str(path))
    assert coco.getCatIds() == [1] and coco.loadCats(1)[0]["name"] == "object"
    raw = read_json(path)
    assert len(coco.getImgIds()) == len(raw["images"]) == 5
    for ann in raw["annotations"]:
        ours = store.decode_mask(ann["segmentation"])
        theirs = coco.annToMask(coco.loadAnns(ann["id"])[0]).astype(bool)
        assert np.array_equal(ours, theirs)
        assert ann["bbox"] == xywh(ours) and ann["area"] == int(ours.sum()) and ann["iscrowd"] == 0
        img = coco.loadImgs(ann["image_id"])[0]
        truth = square_mask(112, 20 + 4 * img["frame"], 20, 36)
        assert mask_iou(ours, truth) > 0.7


def test_labels_written_at_the_stored_resolution(tmp_path):
    write_square_video(tmp_path, "big", "train", scale=2)
    store.write_manifest(tmp_path, source="test")
    out = label_dataset(tmp_path, PseudoLabelConfig(splits=["train"]), log=lambda m: None)
    raw = read_json(tmp_path / "labels" / "pseudo_train.json")
    assert {(i["width"], i["height"]) for i in raw["images"]} == {(224, 224)}
    ann = raw["annotations"][0]
    assert ann["segmentation"]["size"] == [224, 224]
    assert mask_iou(store.decode_mask(ann["segmentation"]), square_mask(224, 40, 40, 72)) > 0.7
    assert out["quality"]["train"]["moved"]["recall"] == 1.0


def test_label_dataset_on_simulated_stacks_and_resume(tiny_sim, tmp_path, monkeypatch):
    root = tmp_path / "sim"
    shutil.copytree(tiny_sim, root)  # labels must not leak into the shared fixture
    st = store.Store(root)
    cfg = PseudoLabelConfig()
    out = label_dataset(root, cfg, log=lambda m: None)
    labels = root / "labels"
    for split in store.SPLITS:
        coco = read_json(labels / f"pseudo_{split}.json")
        recs = st.videos(split)
        assert len(coco["images"]) == sum(r.num_frames - 1 for r in recs)
        for img in coco["images"]:
            assert (root / img["file_name"]).is_file() and img["file_name"].startswith("videos/")
            assert (img["width"], img["height"]) == (64, 64)
        assert {a["image_id"] for a in coco["annotations"]} <= {i["id"] for i in coco["images"]}
        assert len({a["id"] for a in coco["annotations"]}) == len(coco["annotations"])
        q = out["quality"][split]
        assert q is not None and q["frames"] == len(coco["images"]) and (labels / f"quality_{split}.json").is_file()
        assert len(list((labels / ".partial" / split).glob("*.json"))) == len(recs)
    assert config_lib.load(PseudoLabelConfig, labels / "pseudo_label.yaml") == cfg
    assert out["pairs"] == sum(r.num_frames - 1 for r in st.videos()) and 0 < out["flow_seconds"] < out["seconds"]

    # Resume: every video is done, so nothing is labelled again and the files come out the same.
    before = (labels / "pseudo_train.json").read_bytes()
    import opa.motion.pseudo_labels as pl

    def boom(*args, **kwargs):
        raise AssertionError("a finished video was labelled again")

    monkeypatch.setattr(pl, "label_video", boom)
    again = label_dataset(root, cfg, log=lambda m: None)
    assert (labels / "pseudo_train.json").read_bytes() == before
    assert all(s["resumed"] == s["videos"] and s["labelled"] == 0 for s in again["splits"].values())
    monkeypatch.undo()

    # One lost partial result: only that video is labelled again.
    victim = st.videos("train")[0].name
    (labels / ".partial" / "train" / f"{victim}.json").unlink()
    calls = []
    real = pl.label_video
    monkeypatch.setattr(pl, "label_video", lambda st_, rec, *a: calls.append(rec.name) or real(st_, rec, *a))
    label_dataset(root, cfg, log=lambda m: None)
    assert calls == [victim]
    assert (labels / "pseudo_train.json").read_bytes() == before

    # Other settings: earlier partial results are redone, not mixed in.
    calls.clear()
    msgs: list[str] = []
    label_dataset(root, PseudoLabelConfig(threshold=0.02, splits=["val"]), log=msgs.append)
    assert calls == [r.name for r in st.videos("val")] and any("relabelled" in m for m in msgs)


def test_cvp_style_ground_truth_without_masks_skips_quality(tmp_path):
    frames = [scene(112, [(20 + 4 * t, 20, 36)]) for t in range(3)]
    gt = {"objects": [{"id": 1}], "frames": [[{"id": 1, "visible": True, "box": [0, 0, 10, 10], "mask": None,
                                               "center": [5.0, 5.0], "position": None, "quaternion": None}]] * 3}
    store.write_video(tmp_path, "cvp", frames, {"split": "train"}, gt)
    store.write_manifest(tmp_path, source="test")
    msgs: list[str] = []
    out = label_dataset(tmp_path, PseudoLabelConfig(splits=["train"]), log=msgs.append)
    assert out["quality"]["train"] is None and not (tmp_path / "labels" / "quality_train.json").exists()
    assert any("without masks" in m for m in msgs)
    assert len(read_json(tmp_path / "labels" / "pseudo_train.json")["annotations"]) == 2


def test_config_loads_nested_flow_and_split_overrides(tmp_path):
    cfg = config_lib.load(PseudoLabelConfig, overrides=["flow.backend=farneback", "splits=train,val", "size=64"])
    assert cfg.flow.backend == "farneback" and cfg.splits == ("train", "val") and cfg.size == 64
    config_lib.save(cfg, tmp_path / "c.yaml")
    assert config_lib.load(PseudoLabelConfig, tmp_path / "c.yaml") == cfg
    with pytest.raises(config_lib.ConfigError):
        config_lib.load(PseudoLabelConfig, overrides=["splits=train,everything"])
    with pytest.raises(config_lib.ConfigError):
        config_lib.load(PseudoLabelConfig, overrides=["flow.backend=spynet"])


# ---------------------------------------------------------------- RAFT


def test_raft_without_weights_names_the_expected_file(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setattr(torch.hub, "_hub_dir", None)  # restored after the test; set_dir changes it
    torch.hub.set_dir(str(tmp_path / "hub"))
    expected = tmp_path / "hub" / "checkpoints" / "raft_small_C_T_V2-01064c6d.pth"
    with pytest.raises(FileNotFoundError) as err:
        flow_fn(FlowConfig(backend="raft"))
    msg = str(err.value)
    assert str(expected) in msg and "\n" not in msg and "raft_weights" in msg
    with pytest.raises(FileNotFoundError, match="raft_large_C_T_SKHT_V2"):
        flow_fn(FlowConfig(backend="raft", raft_model="large"))
    with pytest.raises(FileNotFoundError, match="nothing.pth"):
        flow_fn(FlowConfig(backend="raft", raft_weights=str(tmp_path / "nothing.pth")))


def test_raft_runs_with_weights_from_a_file(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "raft.pth"
    torch.save(raft_small(weights=None).state_dict(), path)
    flow = flow_fn(FlowConfig(backend="raft", raft_weights=str(path), raft_updates=1))
    a, b = texture(64, 64, 1), texture(64, 64, 2)
    out = flow(a, b)  # 64 px: upsampled to RAFT's 128 px minimum and scaled back
    assert out.shape == (64, 64, 2) and out.dtype == np.float32 and np.isfinite(out).all()
    odd = flow(texture(130, 140, 1), texture(130, 140, 2))  # padded to multiples of 8, cropped back
    assert odd.shape == (130, 140, 2)
    with pytest.raises(ValueError, match="raft_large"):
        flow_fn(FlowConfig(backend="raft", raft_weights=str(path), raft_model="large"))


def test_a_longer_gap_finds_slow_motion_and_flow_size_keeps_labels_at_model_size(tmp_path):
    write_square_video(tmp_path, "slow", "train", n=6, step=1)  # 1 px a frame at 112: under the 1.12 px bar
    store.write_manifest(tmp_path, source="test")
    one = label_dataset(tmp_path, PseudoLabelConfig(splits=["train"]), log=lambda m: None)
    assert one["quality"]["train"]["pseudo_masks"] == 0
    two = label_dataset(tmp_path, PseudoLabelConfig(splits=["train"], gap=2), log=lambda m: None)
    coco = read_json(tmp_path / "labels" / "pseudo_train.json")
    assert [im["frame"] for im in coco["images"]] == [0, 1, 2, 3]  # frames with a frame 2 later
    q = two["quality"]["train"]
    assert q["pseudo_masks"] == 4 and q["moved"]["recall"] == 1.0 and q["moved"]["gt_objects"] == 4

    # Flow at twice the model size (a 224 px video): the same masks, at model resolution.
    big = tmp_path / "big"
    write_square_video(big, "square", "train", scale=2)
    store.write_manifest(big, source="test")
    fine = label_dataset(big, PseudoLabelConfig(splits=["train"], flow_size=224), log=lambda m: None)
    assert fine["quality"]["train"]["moved"]["recall"] == 1.0 and fine["quality"]["train"]["precision"] == 1.0


# ---------------------------------------------------------------- background is not an object


def write_plain_video(root: Path, name: str, n: int = 3) -> None:
    """A plain grey video without ground truth: what moves is only what a patched flow says."""
    store.write_video(root, name, [np.full((112, 112, 3), 200, np.uint8)] * n, {"split": "train", "source": "test"})
    store.write_manifest(root, source="test")


def patch_flow(monkeypatch, field: np.ndarray) -> None:
    import opa.motion.pseudo_labels as pl
    monkeypatch.setattr(pl, "flow_fn", lambda cfg: lambda a, b: field.copy())


def test_a_region_over_max_area_is_background_and_counted(tmp_path, monkeypatch):
    # 79 of 112 rows (70% of the frame) brighten and "move", as a lighting change looks to flow; a small
    # square below moves on its own.
    field = np.zeros((112, 112, 2), np.float32)
    field[:79, :, 0] = 3.0
    field[90:106, 40:56, 0] = -2.0
    patch_flow(monkeypatch, field)
    write_plain_video(tmp_path, "light")
    msgs: list[str] = []
    out = label_dataset(tmp_path, PseudoLabelConfig(splits=["train"], camera="still"), log=msgs.append, viz=1)
    coco = read_json(tmp_path / "labels" / "pseudo_train.json")
    assert len(coco["annotations"]) == 2  # one per frame pair: the square's
    for ann in coco["annotations"]:
        assert mask_iou(store.decode_mask(ann["segmentation"]), square_mask(112, 40, 90, 16)) > 0.6
    assert out["splits"]["train"]["background_dropped"] == {"max_area": 2, "camera_tol": 0}
    assert coco["info"]["background_dropped"] == {"max_area": 2, "camera_tol": 0}
    assert sum("2 moving region(s) dropped as background: 2 over max_area 0.5" in m for m in msgs) == 1
    # The figure shows the kept mask only: the big region is dimmed like the rest of the background.
    fig = read_image(out["viz"][0])
    last = 3 * (224 + 4)  # the masks panel: 112 px frames drawn at 2 x, 4 px apart, under an 18 px title
    assert fig[18 + 2 * 40, last + 2 * 56].max() < 100 and fig[18 + 2 * 98, last + 2 * 50].min() > 150

    # max_area 1: the paper's rule keeps the region as a mask.
    kept = label_dataset(tmp_path, PseudoLabelConfig(splits=["train"], camera="still", max_area=1.0),
                         log=lambda m: None)
    assert kept["splits"]["train"]["annotations"] == 4
    assert kept["splits"]["train"]["background_dropped"] == {"max_area": 0, "camera_tol": 0}


def pan_field(size: int, hom: np.ndarray) -> np.ndarray:
    from opa.motion.camera import motion_field
    return motion_field(hom, size, size)


def test_a_region_moving_as_the_fitted_camera_is_background_and_an_object_is_not():
    from opa.motion import camera
    from opa.motion.hulls import drop_background

    # A pan of 2 px and a slight zoom: what the camera does to every pixel but the object's.
    hom = np.array([[1.01, 0.0, 2.0], [0.0, 1.01, 0.5], [0.0, 0.0, 1.0]])
    field = pan_field(112, hom)
    field[60:80, 20:40] = (-1.5, 2.5)  # the object falls and slides against the pan
    fitted = camera.fit_motion(field)
    wall = np.array([[70, 10], [100, 10], [100, 40], [70, 40]], np.int32)  # a patch of background
    block = np.array([[20, 60], [39, 60], [39, 79], [20, 79]], np.int32)
    cfg = PseudoLabelConfig(camera="auto")
    kept, dropped = drop_background([wall, block], field, fitted, cfg)
    assert [k.tolist() for k in kept] == [block.tolist()] and dropped == {"max_area": 0, "camera_tol": 1}
    # camera_tol 0 (off), or no fitted motion (camera: still): both stay.
    assert len(drop_background([wall, block], field, fitted, PseudoLabelConfig(camera_tol=0))[0]) == 2
    assert len(drop_background([wall, block], field, None, cfg)[0]) == 2
    # A still camera (H = identity) says nothing about a region that hardly moves: a plain block whose
    # interior flow is zero while its edges moved stays a label.
    edges = np.zeros((112, 112, 2), np.float32)
    edges[60:80, 20:22, 0] = edges[60:80, 38:40, 0] = 3.0
    assert len(drop_background([block], edges, np.eye(3), cfg)[0]) == 1


def test_camera_tol_drops_what_moves_with_the_camera_where_auto_left_the_flow_as_it_was(tmp_path, monkeypatch):
    # The camera pans 0.7 px: under the 1.12 px bar, so camera: auto does not take it out of the frame. A nearer
    # surface, sliding with the view a little faster (1.25 px), clears the bar all the same; the object moves
    # against the pan.
    field = pan_field(112, np.array([[1.0, 0.0, 0.7], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    field[5:35, 60:105, 0] = 1.25
    field[70:90, 15:35] = (-2.0, 1.0)
    patch_flow(monkeypatch, field)
    write_plain_video(tmp_path, "car")
    msgs: list[str] = []
    out = label_dataset(tmp_path, PseudoLabelConfig(splits=["train"]), log=msgs.append)
    split = out["splits"]["train"]
    assert split["camera_moved"] == 0  # auto left the flow as it was
    assert split["annotations"] == 2 and split["background_dropped"] == {"max_area": 0, "camera_tol": 2}
    for ann in read_json(tmp_path / "labels" / "pseudo_train.json")["annotations"]:
        assert mask_iou(store.decode_mask(ann["segmentation"]), square_mask(112, 15, 70, 20)) > 0.6
    assert any("2 moving as the camera does (camera_tol 0.5 px)" in m for m in msgs)
    # The paper's rule (camera: still) fits no camera motion: the surface is a mask too.
    still = label_dataset(tmp_path, PseudoLabelConfig(splits=["train"], camera="still"), log=lambda m: None)
    assert still["splits"]["train"]["annotations"] == 4


def test_everything_background_says_so(tmp_path, monkeypatch):
    field = np.zeros((112, 112, 2), np.float32)
    field[:, :, 1] = 2.0  # the whole frame shifts, and camera: still does not take it out
    patch_flow(monkeypatch, field)
    write_plain_video(tmp_path, "pan")
    msgs: list[str] = []
    label_dataset(tmp_path, PseudoLabelConfig(splits=["train"], camera="still"), log=msgs.append)
    assert any("pan: no pseudo masks: its 2 moving region(s) all background" in m for m in msgs)


@pytest.mark.parametrize("kw, name", [({"max_area": 0.0}, "max_area"), ({"max_area": 1.5}, "max_area"),
                                      ({"camera_tol": -0.1}, "camera_tol")])
def test_bad_background_limits_name_the_option(kw, name):
    with pytest.raises(ValueError, match=name):
        PseudoLabelConfig(**kw)
