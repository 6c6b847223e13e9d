"""Recordings of any aspect ratio: a round object stays round, and one recording is split in time."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from opa.data import store
from opa.data.fit import fit_image, map_points
from opa.data.importers import ImportConfig, import_source
from opa.io import write_image

WIDE = (360, 640)  # a 16:9 recording


def disc_frame(centre=(320, 180), radius=60, hw=WIDE) -> np.ndarray:
    f = np.zeros((*hw, 3), np.uint8)
    cv2.circle(f, centre, radius, (255, 255, 255), -1)
    return f


def extent(frame: np.ndarray) -> tuple[float, float, np.ndarray]:
    """(width, height, centroid (x, y)) of the bright pixels."""
    ys, xs = np.nonzero(frame[..., 0] > 127)
    return xs.max() - xs.min() + 1, ys.max() - ys.min() + 1, np.array([xs.mean(), ys.mean()])


@pytest.mark.parametrize("how", ["crop", "pad", "stretch"])
def test_a_disc_stays_round_unless_stretched_and_points_follow_the_frame(how):
    centre = (300, 200)
    out = fit_image(disc_frame(centre), (64, 64), how)
    assert out.shape == (64, 64, 3)
    w, h, c = extent(out)
    if how == "stretch":
        assert w / h < 0.7  # 640 -> 64 across but 360 -> 64 down: squashed
    else:
        assert abs(w - h) <= 1
    assert np.allclose(map_points(np.array(centre, float), WIDE, (64, 64), how), c, atol=0.6)


def test_pad_keeps_the_whole_frame_and_crop_only_its_centre():
    edge = disc_frame(centre=(40, 180), radius=30)  # near the left edge
    padded, cropped = fit_image(edge, (64, 64), "pad"), fit_image(edge, (64, 64), "crop")
    assert padded[..., 0].max() == 255 and cropped[..., 0].max() == 0  # the crop cuts the left 140 px away
    assert padded[:9].max() == 0 and padded[-9:].max() == 0  # black bars above and below a 16:9 frame


def write_wide_frames(folder: Path, n: int, hw=WIDE) -> None:
    for i in range(n):
        write_image(folder / f"{i:04d}.png", disc_frame(centre=(320 + 2 * i, 180), radius=50, hw=hw))


@pytest.mark.parametrize("how", ["crop", "pad", "stretch"])
def test_import_fits_a_wide_recording_as_asked(tmp_path, how):
    write_wide_frames(tmp_path / "clip", 12)
    msgs: list[str] = []
    import_source(tmp_path / "clip", tmp_path / "ds", ImportConfig(size=64, fit=how), log=msgs.append)
    ds = store.Store(tmp_path / "ds")
    assert ds.manifest["frame_size"] == [64, 64]
    w, h, _ = extent(ds.read_frame("clip", 0))
    assert (w / h < 0.7) if how == "stretch" else abs(w - h) <= 1
    said = {"crop": "cropping the centre 360x360 of 640x360, then 360x360 -> 64x64 (fit crop)",
            "pad": "padding 640x360 with black bars to 640x640, then 640x640 -> 64x64 (fit pad)",
            "stretch": "stretching 640x360 to 64x64 (fit stretch: the scene squashed)"}[how]
    assert sum(said in m for m in msgs) == 1  # one line per source, not per frame


def test_without_size_a_wide_recording_is_cropped_to_its_short_side(tmp_path):
    write_wide_frames(tmp_path / "clip", 12)
    import_source(tmp_path / "clip", tmp_path / "ds", ImportConfig(), log=lambda m: None)
    assert store.Store(tmp_path / "ds").manifest["frame_size"] == [360, 360]


def test_one_recording_cut_into_clips_is_split_in_time(tmp_path):
    write_wide_frames(tmp_path / "street", 96, hw=(36, 64))
    msgs: list[str] = []
    summary = import_source(tmp_path / "street", tmp_path / "ds",
                            ImportConfig(clip_length=16, splits="0.5,0.25,0.25"), log=msgs.append)
    ds = store.Store(tmp_path / "ds")
    order = sorted(summary["imported"])
    splits = [ds.meta(n)["split"] for n in order]
    assert splits == ["train", "train", "train", "val", "test", "test"]  # contiguous: train first, test last
    frames = {k: set() for k in store.SPLITS}
    for n, split in zip(order, splits):
        frames[split] |= set(ds.meta(n)["source_frames"])
    assert not (frames["train"] & frames["val"]) and not (frames["val"] & frames["test"])
    assert max(frames["train"]) < min(frames["val"]) <= max(frames["val"]) < min(frames["test"])
    assert any("6 clips of 16 frames split in time (train 3, val 1, test 2)" in m for m in msgs)


def test_a_folder_of_recordings_keeps_each_whole_in_one_split(tmp_path):
    for k in range(4):
        write_wide_frames(tmp_path / "src" / f"v{k}", 32, hw=(36, 64))
    summary = import_source(tmp_path / "src", tmp_path / "ds", ImportConfig(clip_length=16, splits="0.5,0.25,0.25"),
                            log=lambda m: None)
    ds = store.Store(tmp_path / "ds")
    for k in range(4):
        assert len({ds.meta(n)["split"] for n in summary["imported"] if n.startswith(f"v{k}_")}) == 1


def test_split_by_time_needs_clips():
    with pytest.raises(ValueError, match="split_by=time needs clip_length"):
        ImportConfig(split_by="time")
