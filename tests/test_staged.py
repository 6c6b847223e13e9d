"""The staged schedule: the detection cache stands in for the segmenter exactly, goes stale with it,
resumes, and a staged run moves from stage 1 to joint training with one log and checkpoint sequence."""
from __future__ import annotations

import csv
import shutil
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from opa import config as config_lib
from opa.model import movers
from opa.data.clips import ClipConfig, ClipDataset, collate_clips
from opa.io import read_json
from opa.model.opa import OPA
from opa.training import cache as cache_mod
from opa.training.cache import CacheConfig, CachedClips, build_cache, frame_objects
from opa.training.train import TrainConfig, load_checkpoint, train

TINY = Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"
NATIVE_BF16 = pytest.mark.native_bf16  # skipped where bfloat16 is emulated (tests/conftest.py)
QUIET = lambda m: None  # noqa: E731


def _cfg(*overrides: str) -> TrainConfig:
    return config_lib.load(TrainConfig, TINY, list(overrides))


@pytest.fixture(scope="module")
def segmenter_run(tiny_labels, tmp_path_factory) -> Iterator[Path]:
    """A joint run, for its pre-trained segmenter (OUT/pretrain-seg/segmenter.pt)."""
    out = tmp_path_factory.mktemp("seg_run")
    train(tiny_labels, out, _cfg("schedule=joint", "max_steps=1"), log=QUIET)
    for checkpoints in (out / "checkpoints", out / "pretrain-seg" / "checkpoints"):  # 760 MB the tests never read
        shutil.rmtree(checkpoints)
    yield out / "pretrain-seg" / "segmenter.pt"
    shutil.rmtree(out, ignore_errors=True)


def _model(seg: Path, oracle: bool = False, *overrides: str) -> OPA:
    from opa.training.train import load_segmenter_weights

    torch.manual_seed(0)
    model = OPA(_cfg(*overrides).model, oracle=oracle)
    load_segmenter_weights(model, seg)
    return model.eval()


@pytest.mark.parametrize("oracle,mask_size", [(False, 14), (True, 14), (False, 28), (True, 28)])
def test_cached_rollout_equals_the_live_segmenter(tiny_labels, segmenter_run, tmp_path, oracle, mask_size):
    """Stage 1 trains on exactly what the segmenter would give: same frames, same predictions (with G's
    masks at 28 px too: the cache keeps them at that resolution, D still reads 14)."""
    model = _model(segmenter_run, oracle, f"model.generator.mask_size={mask_size}",
                   "model.generator.appearance=warp", "model.copy_from=input")
    clips = ClipConfig(size=64, start=0, stride=1, context=1, horizon=2)
    folder = build_cache(model, tiny_labels, tmp_path, CacheConfig(every=1, batch_size=3), log=QUIET)
    assert read_json(folder / "index.json")["masks"] == mask_size
    cached = next(iter(DataLoader(CachedClips(folder, "train", clips), batch_size=2)))
    assert cached["masks"].shape[-1] == mask_size
    live = collate_clips([ClipDataset(tiny_labels, "train", clips)[i] for i in range(2)])
    assert torch.equal(cached["frames"], live["frames"])
    with torch.no_grad():
        want = model.rollout(live["frames"][:, 0], 2, live["gt"])
        got = model.cached_rollout(cached["frames"][:, 0], frame_objects(cached), 2)
    for w, g in zip(want, got):
        assert torch.equal(w["valid"], g["valid"])
        assert torch.allclose(w["boxes"], g["boxes"], atol=1e-4)
        # Features are stored in float16: the frames agree to well under one grey level.
        assert (w["I_hat"] - g["I_hat"]).abs().max() < 2e-3


def test_with_movers_the_cache_holds_what_the_live_model_finds_by_motion(tiny_labels, segmenter_run, tmp_path):
    """model.movers at two context frames: the cache's rows of what moved are the ones the live model finds,
    so stage 1 trains on the entities (and their measured motion) that evaluation's rollout will have."""
    model = _model(segmenter_run, False, "model.movers=true", "model.min_score=0.9", "model.dynamics.velocity=true",
                   "model.generator.appearance=warp", "model.copy_from=input")
    clips = ClipConfig(size=64, start=2, stride=1, context=2, horizon=2)
    folder = build_cache(model, tiny_labels, tmp_path, CacheConfig(every=1, batch_size=3), log=QUIET)
    ds = CachedClips(folder, "train", clips)
    cached = next(iter(DataLoader(ds, batch_size=len(ds))))
    objects = frame_objects(cached)
    assert objects.by_motion is not None and objects.by_motion[:, 1].any(), "nothing found by motion"
    live = collate_clips([ClipDataset(tiny_labels, "train", clips)[i] for i in range(len(ds))])
    assert torch.equal(cached["frames"], live["frames"])
    with torch.no_grad():
        want = model.rollout(live["frames"][:, 1], 2, history=live["frames"][:, :1])
        got = model.cached_rollout(cached["frames"][:, 1], objects, 2, context=2)
        state = model.source.observe_cached(objects, 2, None).state
    assert state.seen is not None and state.seen[state.valid].abs().sum() > 0
    for w, g in zip(want, got):
        assert torch.equal(w["valid"], g["valid"])
        assert torch.allclose(w["boxes"], g["boxes"], atol=1e-4)
    # One context frame: what the cache found by motion in the input frame is no entity (a rollout has no
    # frame before it to find it in).
    one = model.source.observe_cached(objects.since(1), 1, None).state
    alone = model.source.entities_of([movers.without_movers(d) for d in objects.since(1).detections(0)])
    assert torch.equal(one.boxes, alone.boxes) and torch.equal(one.valid, alone.valid)


@pytest.mark.native_bf16
def test_bf16_cache_holds_close_detections_under_its_own_key(tiny_labels, segmenter_run, tmp_path):
    """cache.bf16 runs the segmenter under bfloat16 autocast: its own cache, the same frames, close boxes."""
    model = _model(segmenter_run)
    # Every 2nd frame of the training videos: emulated bf16 (a CPU without bfloat16 units) is slow.
    clips = ClipConfig(size=64, start=0, stride=2, context=1, horizon=2)
    full = build_cache(model, tiny_labels, tmp_path / "a", CacheConfig(every=2, batch_size=3, splits=("train",)),
                       log=QUIET)
    half = build_cache(model, tiny_labels, tmp_path / "b",
                       CacheConfig(every=2, batch_size=3, splits=("train",), bf16=True), log=QUIET)
    assert full.name != half.name  # a bf16 cache is never read as a float32 one
    a = next(iter(DataLoader(CachedClips(full, "train", clips), batch_size=2)))
    b = next(iter(DataLoader(CachedClips(half, "train", clips), batch_size=2)))
    assert torch.equal(a["frames"], b["frames"]) and b["feats"].dtype == torch.float16
    both = (a["count"] > 0) & (b["count"] > 0)
    assert both.any()
    top_a, top_b = a["boxes"][..., 0, :][both], b["boxes"][..., 0, :][both]
    assert (top_a - top_b).abs().median() < 2.0  # pixels at 64 px: bf16 moves a box by little


def test_motion_window_is_where_most_moved():
    frames = [0, 2, 4, 6, 8, 10]
    moving = {0: 0.0, 2: 0.1, 4: 0.3, 6: 0.3, 8: 0.0, 10: 0.2}
    assert cache_mod.motion_window(frames, 2, moving) == [4, 6]
    assert cache_mod.motion_window(frames, 3, moving) == [2, 4, 6]
    assert cache_mod.motion_window(frames, 2, None) == [0, 2]  # nothing seen moving: the earliest
    assert cache_mod.motion_window(frames, 6, moving) == frames and cache_mod.motion_window(frames, 0, moving) == frames


def test_cache_window_holds_each_training_videos_motion(tiny_labels, segmenter_run, tmp_path):
    """staged.cache.window: each training video keeps the window of frames where its pseudo labels moved most
    (validation videos all of theirs), clips start only inside it, and other labels make another cache."""
    from opa.data.coco import moving_share

    model = _model(segmenter_run)
    moving = moving_share(read_json(tiny_labels / "labels" / "pseudo_train.json"))
    folder = build_cache(model, tiny_labels, tmp_path, CacheConfig(every=2, window=3), log=QUIET, moving=moving)
    index = read_json(folder / "index.json")
    assert index["complete"]
    for v in index["videos"]:
        every_other = list(range(0, v["num_frames"], 2))
        if v["split"] == "train":
            assert v["frames"] == cache_mod.motion_window(every_other, 3, moving[v["name"]]) and len(v["frames"]) == 3
        else:
            assert v["frames"] == every_other
    assert any(v["frames"][0] > 0 for v in index["videos"] if v["split"] == "train")  # not just the first frames
    clips = CachedClips(folder, "train", ClipConfig(size=64, starts="random", stride=2, context=1, horizon=2))
    for name, rows, starts in clips.items:
        kept = next(v["frames"] for v in index["videos"] if v["name"] == name)
        assert starts == [kept[0]]  # a 3-frame clip fits the 3-frame window once
    train_clip = ClipConfig(size=64, starts="random", stride=2, context=1, horizon=2)  # 3 cached frames
    with pytest.raises(ValueError, match="staged.cache.window=2: a training clip reads 3 cached frames"):
        build_cache(model, tiny_labels, tmp_path / "short", CacheConfig(every=2, window=2), log=QUIET,
                    moving=moving, clips={"train": [train_clip]})
    flat = {name: {f: 0.0 for f in shares} for name, shares in moving.items()}
    assert build_cache(model, tiny_labels, tmp_path / "flat", CacheConfig(every=2, window=3), log=QUIET,
                       moving=flat).name != folder.name


def test_cache_key_follows_the_segmenter_and_stale_caches_go(tiny_labels, segmenter_run, tmp_path):
    model = _model(segmenter_run)
    cfg = CacheConfig(every=3)
    first = build_cache(model, tiny_labels, tmp_path, cfg, log=QUIET)
    assert build_cache(model, tiny_labels, tmp_path, cfg, log=QUIET) == first  # reused
    with torch.no_grad():
        next(model.segmenter.parameters()).add_(0.01)  # stage 2 trains the segmenter
    messages: list[str] = []
    second = build_cache(model, tiny_labels, tmp_path, cfg, log=messages.append)
    assert second != first and not first.exists()
    assert any("another segmenter" in m for m in messages)
    index = read_json(second / "index.json")
    assert index["complete"] and all(v["frames"] == list(range(0, 10, 3)) for v in index["videos"])


def test_interrupted_cache_build_resumes_at_the_next_video(tiny_labels, segmenter_run, tmp_path, monkeypatch):
    model = _model(segmenter_run)
    cfg = CacheConfig(every=2)
    whole = build_cache(model, tiny_labels, tmp_path / "whole", cfg, log=QUIET)
    real = cache_mod._objects
    calls = {"n": 0}

    def dies_on_the_second_video(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(cache_mod, "_objects", dies_on_the_second_video)
    with pytest.raises(KeyboardInterrupt):
        build_cache(model, tiny_labels, tmp_path / "split", cfg, log=QUIET)
    part = tmp_path / "split" / "cache" / whole.name
    assert read_json(part / "progress.json") == {"videos_done": 1}
    monkeypatch.setattr(cache_mod, "_objects", real)
    seen = []
    monkeypatch.setattr(cache_mod, "_objects", lambda *a, **k: seen.append(1) or real(*a, **k))
    build_cache(model, tiny_labels, tmp_path / "split", cfg, log=QUIET)
    n_videos = len(read_json(whole / "index.json")["videos"])
    assert len(seen) == n_videos - 1  # only the videos not yet written
    for name in ("frames", "boxes", "count", "feats"):
        assert np.array_equal(np.load(whole / f"{name}.npy"), np.load(part / f"{name}.npy"))


def test_cache_refuses_clips_it_does_not_hold(tiny_labels, segmenter_run, tmp_path):
    folder = build_cache(_model(segmenter_run), tiny_labels, tmp_path, CacheConfig(every=2), log=QUIET)
    with pytest.raises(ValueError, match="every 2th frame"):
        CachedClips(folder, "train", ClipConfig(size=64, start=0, stride=1, horizon=2))


def test_stage1_learns_only_dynamics_and_generator(tiny_labels, segmenter_run, tmp_path):
    model = _model(segmenter_run).train()
    clips = ClipConfig(size=64, start=0, stride=2, context=1, horizon=2)
    folder = build_cache(model, tiny_labels, tmp_path, CacheConfig(every=2), log=QUIET)
    batch = next(iter(DataLoader(CachedClips(folder, "train", clips), batch_size=3)))
    seg_before = [p.detach().clone() for p in model.segmenter.parameters()]
    opt = torch.optim.Adam([*model.dynamics.parameters(), *model.generator.parameters()], lr=1e-3)
    first = None
    for _ in range(150):
        terms, _ = model.cached_losses(batch["frames"], frame_objects(batch))
        first = first or float(terms["L_pred"])
        if float(terms["L_pred"]) < 0.7 * first:
            break
        opt.zero_grad()
        terms["L"].backward()
        assert all(p.grad is None for p in model.segmenter.parameters())
        opt.step()
    assert float(terms["L_pred"]) < 0.7 * first
    assert all(torch.equal(a, b) for a, b in zip(seg_before, model.segmenter.parameters()))


def _stages(run: Path) -> list[tuple[int, float]]:
    rows = []
    for f in sorted((run / "logs").glob("version_*/metrics.csv")):
        with open(f, newline="") as fh:
            rows += [(int(r["step"]), float(r["train/stage"])) for r in csv.DictReader(fh) if r.get("train/stage")]
    return rows


def test_staged_run_switches_to_joint_and_resumes_across_the_switch(tiny_labels, segmenter_run, tmp_path):
    cfg = _cfg("staged.epochs=1", "staged.epoch_steps=3", "max_epochs=1", "log_images=0")
    messages: list[str] = []
    train(tiny_labels, tmp_path / "whole", cfg, segmenter=segmenter_run, log=messages.append)
    info = read_json(tmp_path / "whole" / "run.json")
    assert info["finished"] and info["stage"] == 2 and info["stage2_epoch"] == 1
    assert any(m.startswith("stage 2 (joint training) from step 3") for m in messages)
    stages = dict(_stages(tmp_path / "whole"))
    assert {s for st, s in stages.items() if st < 3} == {1.0} and 2.0 in stages.values()
    assert (tmp_path / "whole" / "cache").is_dir()

    # Stopped at the end of stage 1, then resumed: the same weights as the uninterrupted run.
    _stopped_and_resumed_equals(tiny_labels, segmenter_run, cfg, tmp_path, stopped_in=1)


def _stopped_and_resumed_equals(data: Path, seg: Path, cfg: TrainConfig, tmp_path: Path, stopped_in: int) -> None:
    """A run stopped after 3 steps (in stage ``stopped_in``) and resumed ends with the weights of the
    uninterrupted run in ``tmp_path / "whole"``."""
    split = tmp_path / "split"
    train(data, split, replace(cfg, max_steps=3), segmenter=seg, log=QUIET)
    assert read_json(split / "run.json")["stage"] == stopped_in
    train(data, split, cfg, segmenter=seg, resume=True, log=QUIET)
    a = load_checkpoint(tmp_path / "whole" / "checkpoints" / "last.ckpt").state_dict()
    b = load_checkpoint(split / "checkpoints" / "last.ckpt").state_dict()
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)


# OPA once, with velocity. OPA's runs only where bf16 is native: emulated, each takes ~30 s, and there
# precision: auto never picks it (the pixel baselines still cover the bf16 loop on every machine).
@pytest.mark.parametrize("method,extra", [pytest.param("opa-oracle", (), marks=NATIVE_BF16), ("nofactor", ()),
                                          ("nofactor-gt", ()), ("simvp", ()),
                                          pytest.param("opa", ("model.dynamics.velocity=true",), marks=NATIVE_BF16)])
def test_every_method_trains_under_bf16(tiny_labels, segmenter_run, tmp_path, method, extra):
    # configs/cpu.yaml trains under bf16 autocast: D's bf16 outputs meet float32 targets in both stages.
    cfg = _cfg("precision=bf16-mixed", f"method={method}", "staged.epochs=1", "staged.epoch_steps=2",
               "max_epochs=1", "log_images=0", *extra)
    seg = segmenter_run if method.startswith("opa") else None
    train(tiny_labels, tmp_path / "run", cfg, segmenter=seg, log=QUIET)
    info = read_json(tmp_path / "run" / "run.json")
    assert info["finished"] and info["stage"] == 2 and np.isfinite(info["metrics"]["val/mse"])
    if not method.startswith("opa"):
        return
    # Under autocast the segmenter's outputs are bfloat16; the entities and D's boxes must stay float32
    # (bfloat16 centres sit on a ~0.4 px grid at 112 px, coarser than a step's motion).
    model = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.ckpt")
    ds = ClipDataset(tiny_labels, "train", cfg.val_clips, with_gt=True)
    batch = collate_clips([ds[0]])
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        outs = model.rollout(batch["frames"][:, 0], 2, batch["gt"])
    assert outs[0]["boxes_in"].dtype == torch.float32 and outs[1]["boxes"].dtype == torch.float32
    assert outs[0]["M_dyn"].dtype == torch.float32
    assert model.cfg.dynamics.velocity == bool(extra)  # the checkpoint rebuilds the D it trained


def test_resume_without_a_checkpoint_is_a_fresh_run_with_its_segmenter(tiny_labels, segmenter_run, tmp_path):
    """--resume before the first checkpoint must load --segmenter, not train from a random one."""
    cfg = _cfg("schedule=joint", "max_steps=1", "log_images=0")
    train(tiny_labels, tmp_path / "fresh", cfg, segmenter=segmenter_run, log=QUIET)
    messages: list[str] = []
    train(tiny_labels, tmp_path / "resumed", cfg, segmenter=segmenter_run, resume=True, log=messages.append)
    assert any("no checkpoint yet" in m for m in messages)
    a = load_checkpoint(tmp_path / "fresh" / "checkpoints" / "last.ckpt").state_dict()
    b = load_checkpoint(tmp_path / "resumed" / "checkpoints" / "last.ckpt").state_dict()
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
    assert read_json(tmp_path / "resumed" / "run.json")["segmenter"] == str(segmenter_run.resolve())


def test_bounded_cache_holds_whole_videos_trains_on_them_and_goes_on_next_time(tiny_labels, segmenter_run, tmp_path):
    model = _model(segmenter_run)
    clips = ClipConfig(size=64, start=0, stride=1, context=1, horizon=2)
    messages: list[str] = []
    part = build_cache(model, tiny_labels, tmp_path, CacheConfig(every=1), log=messages.append, max_seconds=0.0)
    index = read_json(part / "index.json")
    order = [v["split"] for v in index["videos"]]
    assert order == sorted(order, key=lambda s: s != "val")  # validation first: every stage validates on it
    # Past the bound it stops at the first training video: partial, said so, and trainable.
    assert not index["complete"] and index["videos_done"] == order.index("train") + 1
    assert any("caching bounded" in m for m in messages)
    assert len(CachedClips(part, "train", clips)) == 1
    assert len(CachedClips(part, "val", clips)) == order.count("val")
    # The next build with the same segmenter goes on where it stopped and ends with the whole cache.
    whole = build_cache(model, tiny_labels, tmp_path / "whole", CacheConfig(every=1), log=QUIET)
    again = build_cache(model, tiny_labels, tmp_path, CacheConfig(every=1), log=QUIET)
    assert again == part and read_json(again / "index.json")["complete"]
    for name in ("frames", "boxes", "feats"):
        assert np.array_equal(np.load(whole / f"{name}.npy"), np.load(again / f"{name}.npy"))
    assert len(CachedClips(again, "train", clips)) == order.count("train")


def test_cache_holds_only_the_frames_its_clips_read(tiny_labels, segmenter_run, tmp_path):
    # With fixed starts a clip reads 3 of a video's frames: caching the others would spend the bound for nothing.
    model = _model(segmenter_run)
    fixed = ClipConfig(size=64, starts="fixed", start=2, stride=2, context=1, horizon=2)
    too_long = replace(fixed, stride=4)  # frames 2, 6, 10 of a 10-frame video
    part = build_cache(model, tiny_labels, tmp_path / "part", CacheConfig(every=2), log=QUIET,
                       clips={"train": [fixed], "val": [too_long]})
    whole = build_cache(model, tiny_labels, tmp_path / "whole", CacheConfig(every=2), log=QUIET)
    assert part.name != whole.name
    videos = read_json(part / "index.json")["videos"]
    assert [v["frames"] for v in videos if v["split"] == "train"] == [[2, 4, 6]] * 3
    assert not any(v["split"] == "val" for v in videos)  # no clip fits: nothing of them cached
    assert len(CachedClips(part, "val", too_long)) == 0
    with pytest.raises(ValueError, match="long enough"):
        build_cache(model, tiny_labels, tmp_path / "none", CacheConfig(every=2), log=QUIET,
                    clips={"train": [too_long], "val": [too_long]})
    a, b = CachedClips(part, "train", fixed), CachedClips(whole, "train", fixed)
    assert len(a) == len(b) == 3
    for i in range(len(a)):
        x, y = a[i], b[i]
        assert x["video"] == y["video"] and all(torch.equal(x[k], y[k]) for k in ("indices", "frames", "boxes", "feats"))
    # Random starts are offered only where the cache holds the whole clip: here start 2 alone.
    spread = CachedClips(part, "train", replace(fixed, starts="random"))
    assert [int(spread[i]["indices"][0]) for i in range(len(spread))] == [2, 2, 2]


@pytest.mark.parametrize("method", ["opa", "opa-oracle"])
def test_staged_run_goes_dynamics_stage1_joint_and_resumes_across(tiny_labels, segmenter_run, tmp_path, method):
    cfg = _cfg(f"method={method}", "staged.dynamics_share=0.2", "staged.epochs=1", "staged.epoch_steps=3",
               "staged.dynamics_batch_size=3", "max_epochs=1", "log_images=0",
               "model.dynamics.interaction=attention")
    messages: list[str] = []
    train(tiny_labels, tmp_path / "whole", cfg, segmenter=segmenter_run, log=messages.append)
    info = read_json(tmp_path / "whole" / "run.json")
    assert info["finished"] and info["stage"] == 2
    assert any(m.startswith("stage 1 (D and G on the cache) from step 3") for m in messages)
    assert any(m.startswith("stage 2 (joint training) from step 6") for m in messages)
    stages = dict(_stages(tmp_path / "whole"))
    assert {stages[s] for s in (0, 1, 2)} == {0.0} and stages[3] == 1.0 and 2.0 in stages.values()
    # run.json says how the budget went.
    assert info["budget"]["dynamics"]["steps"] == 3 and info["budget"]["stage1"]["steps"] == 3
    assert info["budget"]["joint"]["steps"] == info["steps"] - 6 and "seconds" in info["cache"]

    # Stopped at the end of the dynamics stage, then resumed: the weights of the uninterrupted run.
    _stopped_and_resumed_equals(tiny_labels, segmenter_run, cfg, tmp_path, stopped_in=0)


@pytest.mark.parametrize("method,schedule", [("opa-oracle", "staged"), ("opa", "joint")])
def test_two_context_frames_train_and_evaluate(tiny_labels, segmenter_run, tmp_path, method, schedule):
    from opa.evaluation.loop import EvalConfig
    from opa.evaluation.run import evaluate_run
    from opa.data.clips import gt_since

    cfg = _cfg(f"method={method}", f"schedule={schedule}", "clips.context=2", "val_clips.context=2",
               "model.dynamics.velocity=true", "staged.dynamics_share=0.3", "staged.epoch_steps=2",
               f"max_steps={6 if schedule == 'staged' else 2}", "log_images=0")
    train(tiny_labels, tmp_path / "run", cfg, segmenter=segmenter_run, log=QUIET)
    assert read_json(tmp_path / "run" / "run.json")["finished"]
    clips = ClipConfig(size=64, start=4, stride=1, context=2, horizon=2)
    rep = evaluate_run(tiny_labels, tmp_path / "run", ["copy-last", "static"], tmp_path / "eval",
                       EvalConfig(clips=clips, split="train", samples=1, lpips=False), log=QUIET)["report"]
    assert rep["protocol"]["context"] == 2 and "objects" in rep["models"][method]
    # Scored on one-frame clips it is told it starts at rest, and which clips give it its frames.
    said: list[str] = []
    evaluate_run(tiny_labels, tmp_path / "run", ["copy-last"], tmp_path / "eval1",
                 EvalConfig(clips=replace(clips, context=1), split="train", samples=0, lpips=False), log=said.append)
    assert any("learnt from 2 context frames and these clips give 1" in m and "--start 3 clips.context=2" in m
               for m in said)
    if method != "opa-oracle":
        return  # a segmenter trained for two steps finds too little to test the motion with
    assert rep["models"][method]["objects"]["matched"] > 0
    # The earlier frame changes the prediction: D reads the motion observed between the two.
    model = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.ckpt")
    batch = collate_clips([ClipDataset(tiny_labels, "train", clips, with_gt=True)[0]])
    frames, gt = batch["frames"], batch["gt"]
    with torch.no_grad():
        seen = model.rollout(frames[:, 1], 2, gt, history=frames[:, :1])
        blind = model.rollout(frames[:, 1], 2, gt_since(gt, 1))
    assert seen[0]["boxes_in"].equal(blind[0]["boxes_in"])
    # Exactly, not allclose: six steps of training leave D's reading of the motion small (about 1e-5 here).
    assert not torch.equal(seen[1]["boxes"], blind[1]["boxes"])


def test_a_dynamics_stage_that_needs_no_features_reads_none_and_loses_nothing(tiny_labels, segmenter_run, tmp_path):
    """D reading masks alone and carrying the features: its dynamics-stage batches leave the features out (a
    tenth of the bytes), with the same losses to the last digit."""
    model = _model(segmenter_run, False, "model.dynamics.inputs=mask", "model.dynamics.features=carry").train()
    clips = ClipConfig(size=64, start=0, stride=2, context=1, horizon=2)
    folder = build_cache(model, tiny_labels, tmp_path, CacheConfig(every=2), log=QUIET)
    full = next(iter(DataLoader(CachedClips(folder, "train", clips, frames=False), batch_size=3)))
    slim = next(iter(DataLoader(CachedClips(folder, "train", clips, frames=False, features=False), batch_size=3)))
    assert slim["feats"].shape[3] == 0 and full["feats"].shape[3] == model.cfg.dynamics.feature_channels
    torch.manual_seed(0)
    want = model.dynamics_losses(frame_objects(full))
    got = model.dynamics_losses(frame_objects(slim))
    assert float(want["L_con_box_static"]) > 0
    for k in ("L", "L_con_box", "L_con_patch"):
        assert torch.equal(want[k], got[k]), k


def test_motion_starts_read_the_cache_random_starts_read(tiny_labels, segmenter_run):
    """Motion starts read the frames random ones do: the same cache key, whatever the floor."""
    model = _model(segmenter_run, True, "model.generator.mask_size=28")
    clips = ClipConfig(size=64, start=0, stride=1, context=1, horizon=2)
    key = lambda c: cache_mod.cache_key(model, tiny_labels / "manifest.json", CacheConfig(every=1), {"train": [c]})
    assert key(replace(clips, starts="motion", motion_floor=0.5)) == key(replace(clips, starts="random"))


def test_steps_bound_a_staged_run_so_a_seed_names_one_model(tiny_labels, segmenter_run, tmp_path):
    # A time share for the cache and a time bound that never binds: with max_steps both are ignored but as a net.
    cfg = _cfg("max_steps=4", "max_minutes=30", "staged.share=1.0", "staged.epoch_steps=2",
               "staged.cache.max_share=0.0", "optim.anneal=0.5", "log_images=0")
    for run in ("a", "b"):
        train(tiny_labels, tmp_path / run, cfg, segmenter=segmenter_run, log=QUIET)
    info = read_json(tmp_path / "a" / "run.json")
    assert info["steps"] == 4 and "cut_short" not in info
    assert info["cache"]["complete"]  # cached whole: a share of the time bound would make the data depend on speed
    a = load_checkpoint(tmp_path / "a" / "checkpoints" / "last.ckpt").state_dict()
    b = load_checkpoint(tmp_path / "b" / "checkpoints" / "last.ckpt").state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_time_bound_that_stops_a_stepped_run_says_so_and_records_where(tiny_labels, segmenter_run, tmp_path):
    messages: list[str] = []
    cfg = _cfg("max_steps=100000", "max_minutes=0.001", "staged.epoch_steps=2", "log_images=0")
    train(tiny_labels, tmp_path / "run", cfg, segmenter=segmenter_run, log=messages.append)
    info = read_json(tmp_path / "run" / "run.json")
    assert info["finished"] and info["cut_short"] == {"step": info["steps"], "of": 100000}
    assert any("stopped training at step" in m and "max_steps 100000" in m for m in messages)
