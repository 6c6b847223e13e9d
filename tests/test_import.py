"""`opa import`: video files, frame folders and the CVP layout into the dataset layout."""
from __future__ import annotations

import shutil
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from opa import config as opa_config
from opa.cli import main
from opa.data import store
from opa.data.importers import ImportConfig, import_source
from opa.data.inspect import summarize
from opa.io import read_json, write_image

RED = (255, 0, 0)
SQUARE = 16


def square_frame(i: int, size: int = 64, color=RED) -> np.ndarray:
    """A black frame with a coloured square that moves 2 px right per frame."""
    f = np.zeros((size, size, 3), np.uint8)
    f[10:10 + SQUARE, 2 * i:2 * i + SQUARE] = color
    return f


def write_mp4(path: Path, n: int, size: int = 64, fps: int = 10, color=RED, faststart: bool = False) -> Path:
    """An mp4 of the moving square; ``faststart`` puts the index (moov) before the frames."""
    codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
    with av.open(str(path), "w", options={"movflags": "faststart"} if faststart else {}) as c:
        s = c.add_stream(codec, rate=fps)
        s.width = s.height = size
        s.pix_fmt = "yuv420p"
        s.bit_rate = 4_000_000
        for i in range(n):
            for p in s.encode(av.VideoFrame.from_ndarray(square_frame(i, size, color), format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


def run(src, out, log=None, **kw):
    msgs: list[str] = []
    summary = import_source(src, out, ImportConfig(**kw), log=msgs.append if log is None else log)
    return summary, msgs


def frame(out: Path, name: str, i: int) -> np.ndarray:
    return store.Store(out).read_frame(name, i)


# ---------------------------------------------------------------- video files


def test_video_file_frames_content_and_manifest(tmp_path):
    src = write_mp4(tmp_path / "My clip!.mp4", 20)
    out = tmp_path / "ds"
    summary, _ = run(src, out)
    assert summary["imported"] == ["My_clip_"]
    name = summary["imported"][0]
    ds = store.Store(out)
    rec = ds.record(name)
    assert (rec.num_frames, rec.height, rec.width, rec.has_gt) == (20, 64, 64, False)
    assert ds.manifest["frame_size"] == [64, 64]
    assert ds.manifest["source"] == str(src)
    assert sum(ds.manifest["splits"].values()) == 1 and rec.split in store.SPLITS
    meta = ds.meta(name)
    assert meta["kind"] == "video-file" and meta["source"] == str(src)
    assert meta["fps"] == pytest.approx(10.0)
    assert meta["source_frames"] == list(range(20))
    # the square sits where it was drawn (compression only blurs it a little)
    f = frame(out, name, 7)
    patch = f[12:10 + SQUARE - 2, 16:14 + SQUARE].reshape(-1, 3).mean(0)
    assert patch[0] > 200 and patch[1] < 50 and patch[2] < 50
    assert f[40:, :].mean() < 20
    assert opa_config.load(ImportConfig, out / "import.yaml") == ImportConfig()


def test_every_halves_frames_and_records_indices(tmp_path):
    src = write_mp4(tmp_path / "v.mp4", 30)
    summary, _ = run(src, tmp_path / "ds", every=2)
    meta = store.Store(tmp_path / "ds").meta("v")
    assert meta["num_frames"] == 15 and meta["source_frames"] == list(range(0, 30, 2))
    # kept frame 5 is source frame 10: square at x = 20
    f = frame(tmp_path / "ds", "v", 5)
    assert f[12:24, 22:34, 0].mean() > 200 and f[12:24, 2:14, 0].mean() < 50


def test_clip_cutting_names_counts_and_split(tmp_path):
    src = write_mp4(tmp_path / "long.mp4", 50)
    summary, _ = run(src, tmp_path / "ds", clip_length=12, split_by="video")
    assert summary["imported"] == ["long_c000", "long_c001", "long_c002", "long_c003"]  # 2 frames dropped
    ds = store.Store(tmp_path / "ds")
    assert all(r.num_frames == 12 for r in ds.videos())
    assert len({r.split for r in ds.videos()}) == 1  # split_by video: its clips never straddle splits
    metas = [ds.meta(n) for n in summary["imported"]]
    assert [m["clip_index"] for m in metas] == [0, 1, 2, 3]
    assert metas[1]["source_frames"] == list(range(12, 24))


def test_clip_length_below_min_frames_is_config_error():
    with pytest.raises(ValueError, match="clip_length"):
        ImportConfig(clip_length=5, min_frames=11)


def test_too_short_video_is_skipped_with_message(tmp_path):
    (tmp_path / "vids").mkdir()
    src = write_mp4(tmp_path / "vids" / "short.mp4", 6)
    write_mp4(tmp_path / "vids" / "long.mp4", 12)
    summary, msgs = run(tmp_path / "vids", tmp_path / "ds")
    assert summary["imported"] == ["long"]
    assert summary["skipped"][0]["source"] == str(src)
    assert any("short.mp4" in m and "6 frames" in m and "min_frames=11" in m for m in msgs)


def test_folder_of_videos_survives_a_corrupt_file(tmp_path):
    vids = tmp_path / "vids"
    (vids / "sub").mkdir(parents=True)
    write_mp4(vids / "a.mp4", 12)
    write_mp4(vids / "sub" / "b.MOV", 12, color=(0, 255, 0))
    (vids / "broken.mp4").write_bytes(b"not a video at all" * 50)
    summary, msgs = run(vids, tmp_path / "ds")
    assert sorted(summary["imported"]) == ["a", "b"]
    assert [s["source"] for s in summary["skipped"]] == [str(vids / "broken.mp4")]
    assert sum("broken.mp4" in m for m in msgs) == 1
    assert len(store.Store(tmp_path / "ds").videos()) == 2


def test_same_stem_in_two_folders_gets_unique_names(tmp_path):
    for d in ("x", "y"):
        (tmp_path / "vids" / d).mkdir(parents=True)
        write_mp4(tmp_path / "vids" / d / "clip.mp4", 12)
    summary, _ = run(tmp_path / "vids", tmp_path / "ds")
    assert summary["imported"] == ["clip", "clip_2"]


def test_truncated_video_with_its_index_is_imported_with_a_warning(tmp_path):
    whole = write_mp4(tmp_path / "whole.mp4", 30, faststart=True)
    with av.open(str(whole)) as c:
        starts = [p.pos for p in c.demux(video=0) if p.size]
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(whole.read_bytes()[:starts[9]])  # the index still declares 30 frames
    summary, msgs = run(cut, tmp_path / "ds", min_frames=5)
    assert summary["imported"] == ["cut"] and store.Store(tmp_path / "ds").record("cut").num_frames == 9
    assert [m for m in msgs if "declares" in m] == [
        f"{cut}: only 9 of the 30 frames its container declares could be decoded (truncated file?)"]
    _, msgs = run(whole, tmp_path / "ds2")
    assert not [m for m in msgs if "declares" in m]


def test_frame_folders_beside_video_files_are_imported_too(tmp_path):
    vids = tmp_path / "vids"
    write_frames(vids / "shot", 12, size=64)
    write_mp4(vids / "a.mp4", 12)
    summary, _ = run(vids, tmp_path / "ds")
    assert summary["imported"] == ["a", "shot"]
    ds = store.Store(tmp_path / "ds")
    assert ds.meta("shot")["kind"] == "frames" and ds.record("shot").num_frames == 12
    assert int(ds.read_frame("shot", 11)[0, 0, 0]) == 120


def test_unrecognised_source_names_it(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty"):
        run(tmp_path / "empty", tmp_path / "ds")
    (tmp_path / "notes.txt").write_text("hi")
    with pytest.raises(ValueError, match="notes.txt"):
        run(tmp_path / "notes.txt", tmp_path / "ds")


# ---------------------------------------------------------------- frame folders


def write_frames(folder: Path, n: int, size: int = 32, start: int = 1) -> None:
    """frame1.png ... frameN.png whose grey level encodes the frame number."""
    folder.mkdir(parents=True)
    for k in range(start, start + n):
        write_image(folder / f"frame{k}.png", np.full((size, size, 3), 10 * k, np.uint8))


def test_frame_folder_natural_order(tmp_path):
    write_frames(tmp_path / "shot", 12)
    summary, _ = run(tmp_path / "shot", tmp_path / "ds", min_frames=3)
    assert summary["imported"] == ["shot"]
    ds = store.Store(tmp_path / "ds")
    levels = [int(ds.read_frame("shot", i)[0, 0, 0]) for i in range(12)]
    assert levels == [10 * k for k in range(1, 13)]  # frame2 before frame10
    assert ds.meta("shot")["kind"] == "frames" and ds.meta("shot")["fps"] is None


def test_grey_and_rgba_frames_become_rgb(tmp_path):
    d = tmp_path / "mixed"
    d.mkdir()
    cv2.imwrite(str(d / "f0.png"), np.full((16, 16), 100, np.uint8))
    cv2.imwrite(str(d / "f1.png"), np.full((16, 16, 4), 200, np.uint8))
    summary, _ = run(d, tmp_path / "ds", min_frames=2)
    f0, f1 = frame(tmp_path / "ds", "mixed", 0), frame(tmp_path / "ds", "mixed", 1)
    assert f0.shape == f1.shape == (16, 16, 3)
    assert (f0 == 100).all() and (f1 == 200).all()


def test_folder_of_frame_folders_resizes_to_first(tmp_path):
    write_frames(tmp_path / "src" / "a", 4, size=32)
    write_frames(tmp_path / "src" / "b", 4, size=48)
    summary, msgs = run(tmp_path / "src", tmp_path / "ds", min_frames=4)
    assert summary["imported"] == ["a", "b"]
    ds = store.Store(tmp_path / "ds")
    assert ds.manifest["frame_size"] == [32, 32]
    assert [m for m in msgs if "resiz" in m] == [f"{tmp_path / 'src' / 'b'}: resizing 48x48 to 32x32 (fit crop)"]
    assert int(ds.read_frame("b", 2)[5, 5, 0]) == 30


def test_size_option_resizes_every_video(tmp_path):
    write_frames(tmp_path / "shot", 4, size=32)
    summary, msgs = run(tmp_path / "shot", tmp_path / "ds", min_frames=4, size=20)
    assert store.Store(tmp_path / "ds").manifest["frame_size"] == [20, 20]
    assert sum("32x32 to 20x20" in m for m in msgs) == 1


def test_splits_are_seeded_and_cover_sources(tmp_path):
    for k in range(10):
        write_frames(tmp_path / "src" / f"v{k}", 2, size=8)
    s1, _ = run(tmp_path / "src", tmp_path / "ds1", min_frames=2, splits="0.6,0.2,0.2", seed=3)
    s2, _ = run(tmp_path / "src", tmp_path / "ds2", min_frames=2, splits="0.6,0.2,0.2", seed=3)
    m1, m2 = read_json(tmp_path / "ds1" / "manifest.json"), read_json(tmp_path / "ds2" / "manifest.json")
    assert m1["splits"] == {"train": 6, "val": 2, "test": 2}
    assert m1["videos"] == m2["videos"]


# ---------------------------------------------------------------- CVP layout


def cvp_release(root: Path, videos: dict[str, str], centres: dict[str, np.ndarray | None]) -> Path:
    """A tiny ShapeStacks release: frc_35/<v>/rgb-cam_1-NN.jpg, cam_1.npy, splits/s/*.txt."""
    for v in list(videos) + ["unlisted"]:
        d = root / "frc_35" / v
        d.mkdir(parents=True)
        for t in range(32):
            cv2.imwrite(str(d / f"rgb-cam_1-{t:02d}.jpg"), np.full((224, 224, 3), 4 * t, np.uint8))
        c = centres.get(v)
        if c is not None:
            np.save(d / "cam_1.npy", c)
    s = root / "splits" / "s"
    s.mkdir(parents=True)
    for file_name in ("train", "eval", "test"):
        (s / f"{file_name}.txt").write_text("".join(f"{v}\n" for v, sp in videos.items() if sp == file_name))
    return root


def known_centres() -> np.ndarray:
    t = np.arange(32)[:, None]
    return np.stack([np.hstack([0.25 + 0.01 * t, 0.5 + 0 * t]), np.hstack([0.75 + 0 * t, 0.1 + 0.02 * t])], axis=1)


def test_cvp_splits_boxes_and_subsampling(tmp_path):
    c = known_centres()
    root = cvp_release(tmp_path / "shapestacks", {"v0": "train", "v1": "eval", "v2": "test"},
                       {"v0": c, "v1": c, "v2": c[:10]})  # v2: centres for too few frames
    summary, msgs = run(root, tmp_path / "ds", size=112, every=2)
    assert sorted(summary["imported"]) == ["v0", "v1", "v2"]
    assert [s["source"] for s in summary["skipped"]] == [str(root / "frc_35" / "unlisted")]
    assert any("unlisted" in m for m in msgs)
    assert any("v2" in m and "cam_1.npy" in m and "without ground truth" in m for m in msgs)
    ds = store.Store(tmp_path / "ds")
    assert {r.name: r.split for r in ds.videos()} == {"v0": "train", "v1": "val", "v2": "test"}
    assert ds.manifest["frame_size"] == [112, 112]
    assert ds.record("v2").has_gt is False
    rec = ds.record("v0")
    assert rec.num_frames == 16 and rec.has_gt
    meta = ds.meta("v0")
    assert meta["kind"] == "cvp" and meta["source_frames"] == list(range(0, 32, 2))
    # stored frame 3 is source frame 6 (grey level 24; JPEG may move it slightly)
    assert abs(int(ds.read_frame("v0", 3)[50, 50, 0]) - 24) <= 3
    gt = ds.ground_truth("v0")
    assert gt["objects"] == [{"id": 1, "shape": None, "color": None}, {"id": 2, "shape": None, "color": None}]
    assert len(gt["frames"]) == 16
    obj = gt["frames"][3][1]
    cx, cy = c[6, 1] * 112
    assert obj["id"] == 2 and obj["visible"] is True and obj["mask"] is None
    assert obj["center"] == pytest.approx([cx, cy])
    assert obj["box"] == pytest.approx([cx - 17.5, cy - 17.5, cx + 17.5, cy + 17.5])


def test_cvp_frc_folder_itself_and_split_choice(tmp_path):
    root = cvp_release(tmp_path / "ss", {"v0": "train"}, {"v0": known_centres()})
    (root / "splits" / "other").mkdir()
    with pytest.raises(ValueError, match="other, s"):
        run(root, tmp_path / "ds")
    summary, _ = run(root / "frc_35", tmp_path / "ds", cvp_split="s", clip_length=16, min_frames=11)
    assert summary["imported"] == ["v0_c000", "v0_c001"]
    gt = store.Store(tmp_path / "ds").ground_truth("v0_c001")
    assert gt["frames"][0][0]["center"][0] == pytest.approx(known_centres()[16, 0, 0] * 224)


# ---------------------------------------------------------------- resume


def test_resume_skips_finished_videos_and_cleans_leftovers(tmp_path):
    write_frames(tmp_path / "src" / "a", 4)
    write_frames(tmp_path / "src" / "b", 4)
    out = tmp_path / "ds"
    first, _ = run(tmp_path / "src", out, min_frames=4)
    assert first["imported"] == ["a", "b"]
    stamp = {n: (store.video_dir(out, n) / "video.json").stat() for n in ("a", "b")}
    leftover = out / "videos" / ".tmp-c-123-abcdef12"
    (leftover / "frames").mkdir(parents=True)
    second, msgs = run(tmp_path / "src", out, min_frames=4)
    assert second == {"imported": [], "skipped": [], "resumed": ["a", "b"]}
    assert not leftover.exists()
    for n, st in stamp.items():
        now = (store.video_dir(out, n) / "video.json").stat()
        assert (now.st_ino, now.st_mtime_ns) == (st.st_ino, st.st_mtime_ns)
    assert len(store.Store(out).videos()) == 2


def test_resume_of_interrupted_clips_writes_only_the_missing_ones(tmp_path):
    src = write_mp4(tmp_path / "long.mp4", 40)
    out = tmp_path / "ds"
    first, _ = run(src, out, clip_length=12)
    assert first["imported"] == ["long_c000", "long_c001", "long_c002"]
    again, _ = run(src, out, clip_length=12)
    assert again["resumed"] == first["imported"] and again["imported"] == []
    kept = (store.video_dir(out, "long_c000") / "video.json").stat().st_mtime_ns
    shutil.rmtree(store.video_dir(out, "long_c002"))  # as if interrupted before the last clip
    third, _ = run(src, out, clip_length=12)
    assert third["resumed"] == ["long_c000", "long_c001"] and third["imported"] == ["long_c002"]
    assert (store.video_dir(out, "long_c000") / "video.json").stat().st_mtime_ns == kept
    assert len(store.Store(out).videos()) == 3


# ---------------------------------------------------------------- one dataset, one kind of video


def test_nothing_imported_is_an_error_and_leaves_no_dataset(tmp_path, capsys):
    short = write_mp4(tmp_path / "short.mp4", 6)
    out = tmp_path / "ds"
    assert main(["import", str(short), str(out)]) == 2
    err = capsys.readouterr().err
    assert err == (f"opa import: error: {short}: nothing imported (6 frames, fewer than min_frames=11); "
                   f"no dataset written to {out}\n")
    assert not out.exists()


def test_nothing_imported_into_a_dataset_keeps_its_videos(tmp_path):
    write_frames(tmp_path / "src" / "a", 12)
    out = tmp_path / "ds"
    run(tmp_path / "src" / "a", out)
    manifest = (out / "manifest.json").read_text()
    short = write_mp4(tmp_path / "short.mp4", 6)
    with pytest.raises(ValueError, match=f"nothing imported .*; {out} keeps its 1 video"):
        run(short, out)
    assert (out / "manifest.json").read_text() == manifest
    assert [r.name for r in store.Store(out).videos()] == ["a"]


def test_import_with_other_settings_is_refused_and_import_yaml_stays_true(tmp_path):
    write_frames(tmp_path / "src" / "a", 12)
    write_frames(tmp_path / "src" / "b", 12)
    out = tmp_path / "ds"
    run(tmp_path / "src" / "a", out)
    with pytest.raises(ValueError, match=r"import\.yaml: .* other settings \(every: 1 -> 2\); .*another OUT"):
        run(tmp_path / "src" / "a", out, every=2)
    assert opa_config.load(ImportConfig, out / "import.yaml") == ImportConfig()
    # The same settings add another source; giving the size the frames have is the same setting.
    summary, _ = run(tmp_path / "src" / "b", out, size=32)
    assert summary["imported"] == ["b"]
    assert opa_config.load(ImportConfig, out / "import.yaml") == ImportConfig()
    m = store.Store(out).manifest
    assert m["source"] == str(tmp_path / "src" / "a")
    assert m["sources"] == [str(tmp_path / "src" / "a"), str(tmp_path / "src" / "b")]


def test_other_frame_size_or_cvp_release_into_an_import_is_refused(tmp_path):
    write_frames(tmp_path / "src" / "a", 12)
    out = tmp_path / "ds"
    run(tmp_path / "src" / "a", out)
    with pytest.raises(store.DatasetError, match=f"{out}: holds 1 video.* \\(32x32 frames\\); writing 48x48"):
        run(tmp_path / "src" / "a", out, size=48)
    root = cvp_release(tmp_path / "ss", {"v0": "train"}, {"v0": known_centres()})
    with pytest.raises(store.DatasetError, match=f"{out}: holds 1 video.*opa import .*CVP release .*delete"):
        run(root, out, size=32)
    assert [r.name for r in store.Store(out).videos()] == ["a"]


def test_cli_prints_one_summary_and_inspect_counts_only_label_files(tmp_path, capsys):
    write_frames(tmp_path / "src" / "a", 12)
    out = tmp_path / "ds"
    assert main(["import", str(tmp_path / "src"), str(out)]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if "imported" in line]
    assert lines == [f"{out}: imported 1 video(s), 0 already done, 0 skipped; dataset: train 1, val 0, test 0"]
    (out / "labels").mkdir()
    for name in ("pseudo_train.json", "quality_train.json", "pseudo_val.json"):
        (out / "labels" / name).write_text("{}")
    assert summarize(out)["pseudo_labels"] == ["pseudo_train.json", "pseudo_val.json"]
