"""The clip dataset the learning stages read: frame indices, resizing, ground truth."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from opa.data.clips import ClipConfig, ClipDataset, clip_indices, collate_clips, resize_frame, valid_starts
from opa.data.store import Store, decode_mask


def test_paper_protocol_frames_are_4_6_8_10():
    cfg = ClipConfig()
    assert (cfg.start, cfg.stride, cfg.context, cfg.horizon, cfg.size) == (4, 2, 1, 3, 112)
    assert clip_indices(cfg.start, cfg) == [4, 6, 8, 10]
    assert valid_starts(11, cfg) == [4]
    assert valid_starts(10, cfg) == []  # frame 10 missing
    all_cfg = ClipConfig(starts="all", stride=1, context=2, horizon=2)
    assert valid_starts(6, all_cfg) == [0, 1, 2]


def test_clip_frames_are_resized_stored_frames(tiny_sim):
    cfg = ClipConfig(start=1, stride=2, context=1, horizon=3, size=32)
    ds = ClipDataset(tiny_sim, "train", cfg)
    assert len(ds) == 3
    item = ds[0]
    assert item["frames"].shape == (4, 3, 32, 32) and item["frames"].dtype == torch.float32
    assert item["indices"].tolist() == [1, 3, 5, 7]
    st = Store(tiny_sim)
    expected = resize_frame(st.read_frame(item["video"], 5), 32).astype(np.float32) / 255
    assert torch.allclose(item["frames"][2].permute(1, 2, 0), torch.from_numpy(expected))
    assert 0.0 <= item["frames"].min() and item["frames"].max() <= 1.0


def test_ground_truth_scaled_to_model_resolution(tiny_sim):
    cfg = ClipConfig(start=0, stride=3, context=1, horizon=2, size=32)
    ds = ClipDataset(tiny_sim, "test", cfg)
    item = ds[0]
    gt = item["gt"]
    raw = Store(tiny_sim).ground_truth(item["video"])
    n = len(raw["objects"])
    assert gt["boxes"].shape == (3, n, 4) and gt["masks"].shape == (3, n, 32, 32)
    obj = raw["frames"][3][0]  # clip frame 1 is video frame 3
    assert torch.allclose(gt["boxes"][1, 0], torch.tensor(obj["box"], dtype=torch.float32) / 2)
    assert torch.allclose(gt["centers"][1, 0], torch.tensor(obj["center"], dtype=torch.float32) / 2)
    full = decode_mask(obj["mask"])
    assert abs(gt["masks"][1, 0].float().mean().item() - full.mean()) < 0.02
    assert ClipDataset(tiny_sim, "test", cfg, with_gt=False)[0]["gt"] is None


def test_too_short_videos_are_listed_not_returned(tiny_sim):
    ds = ClipDataset(tiny_sim, "train", ClipConfig(start=4, stride=2, horizon=3))  # needs frame 10 of 0..9
    assert len(ds) == 0 and len(ds.too_short) == 3


def test_random_starts_repeat_by_seed_and_epoch(tiny_sim):
    cfg = ClipConfig(starts="random", stride=1, context=1, horizon=1, size=16)
    a, b = ClipDataset(tiny_sim, "train", cfg, seed=5), ClipDataset(tiny_sim, "train", cfg, seed=5)
    starts = [a.start_of(i) for i in range(len(a))]
    assert starts == [b.start_of(i) for i in range(len(b))]
    seen = set()
    for epoch in range(20):
        a.set_epoch(epoch)
        seen |= {a.start_of(0)}
    assert len(seen) > 3 and all(0 <= s <= 8 for s in seen)
    assert len(ClipDataset(tiny_sim, "train", ClipConfig(starts="all", stride=1, context=1, horizon=1))) == 3 * 9


def test_collate_pads_objects_with_valid_mask(tiny_sim):
    cfg = ClipConfig(start=0, stride=1, context=1, horizon=1, size=16)
    ds = ClipDataset(tiny_sim, "train", cfg)
    items = [ds[i] for i in range(len(ds))]
    counts = [it["gt"]["ids"].shape[0] for it in items]
    batch = collate_clips(items)
    assert batch["frames"].shape == (3, 2, 3, 16, 16)
    assert batch["gt"]["boxes"].shape == (3, 2, max(counts), 4)
    assert batch["gt"]["valid"].sum(1).tolist() == counts
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate_clips)
    assert sum(b["frames"].shape[0] for b in loader) == 3


def test_bad_clip_settings_rejected():
    with pytest.raises(ValueError):
        ClipConfig(stride=0)


def test_motion_starts_draw_clips_where_the_flow_saw_motion_and_still_ones_less(tiny_labels):
    """clips.starts=motion: a clip whose frames the pseudo labels mark as moving is drawn more often than one
    where nothing moves, a still clip still gets drawn (motion_floor), and the draw repeats by seed and epoch."""
    from opa.data.coco import moving_share
    from opa.io import read_json

    cfg = ClipConfig(starts="motion", stride=1, context=1, horizon=1, size=16)
    names = [rec.name for rec in Store(tiny_labels).videos("train")]
    # Only frames 6 and 7 move, in every video: start 6 (frames 6, 7) is the only clip all in motion.
    moving = {name: {f: (0.1 if f in (6, 7) else 0.0) for f in range(10)} for name in names}
    ds = ClipDataset(tiny_labels, "train", cfg, seed=1, moving=moving)
    counts = np.zeros(9)
    for epoch in range(300):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            counts[ds.start_of(i)] += 1
    assert counts[6] > 1.5 * counts[5] and counts[5] > 4 * counts[0] > 0  # half a clip moves: in between
    again = ClipDataset(tiny_labels, "train", cfg, seed=1, moving=moving)
    again.set_epoch(299)
    assert [again.start_of(i) for i in range(len(again))] == [ds.start_of(i) for i in range(len(ds))]
    # With the real pseudo labels every start can still be drawn; without them, a clear error.
    real = moving_share(read_json(tiny_labels / "labels" / "pseudo_train.json"))
    assert set(real) == set(names) and all(0 <= v <= 1 for frames in real.values() for v in frames.values())
    w = ClipDataset(tiny_labels, "train", cfg, moving=real).weights
    assert any(x is not None for x in w)
    assert all(x is None or (np.all(x > 0) and abs(x.sum() - 1) < 1e-9) for x in w)
    # No floor: a video where nothing moves is drawn uniformly, not as NaN probabilities.
    still = {**moving, names[0]: {f: 0.0 for f in range(10)}}
    bare = ClipDataset(tiny_labels, "train", ClipConfig(starts="motion", stride=1, context=1, horizon=1, size=16,
                                                          motion_floor=0.0), moving=still)
    assert bare.weights[0] is None and bare.weights[1][0] == 0.0
    assert 0 <= bare.start_of(0) <= 8 and bare.start_of(1) in (5, 6, 7)
    with pytest.raises(ValueError, match="pseudo labels"):
        ClipDataset(tiny_labels, "train", cfg)
