"""opa pretrain-seg: trains on pseudo labels, scores against ground truth, resumes."""
from __future__ import annotations

import json

import pytest
import torch

from opa import config as config_lib
from opa.segmenter.model import SegmenterConfig
from opa.segmenter.pretrain import PretrainSegConfig, pretrain_segmenter

TINY_SEG = SegmenterConfig(backbone="resnet18", init="none", image_size=64, proposals_detect=50, rois_per_image=32)


def _cfg(**kw):
    base = dict(segmenter=TINY_SEG, steps=4, batch_size=2, val_every=2, warmup_steps=1, viz=2, eval_every=3,
                eval_split="train", accelerator="cpu")
    return PretrainSegConfig(**{**base, **kw})


def test_pretrain_writes_segmenter_scores_and_figures_then_resumes(tiny_labels, tmp_path):
    out = tmp_path / "seg"
    messages = []
    report = pretrain_segmenter(tiny_labels, out, _cfg(), log=messages.append)
    assert (out / "segmenter.pt").is_file() and (out / "checkpoints" / "last.ckpt").is_file()
    saved = torch.load(out / "segmenter.pt", weights_only=False)
    assert saved["config"]["image_size"] == 64 and saved["state_dict"]
    ev = json.loads((out / "eval.json").read_text())
    for when in ("before", "after"):
        assert set(ev[when]) >= {"all", "static", "moving", "images"}
        assert ev[when]["all"]["objects"] == ev[when]["static"]["objects"] + ev[when]["moving"]["objects"] > 0
    assert report["mask_AP50"] == ev["after"]["all"]["mask"]["AP50"]
    assert any("after training" in m for m in messages)
    # What the flow saw move in the val video, found by score: no ground truth read, fewer at higher scores.
    found = list(ev["motion_recall"]["recall"].values())
    assert ev["motion_recall"]["masks"] > 0 and all(0 <= r <= 1 for r in found) and found == sorted(found, reverse=True)
    assert any("motion masks on" in m for m in messages)
    assert len(list((out / "viz").glob("detections_*.png"))) == 2 and (out / "viz" / "index.html").is_file()
    assert config_lib.load(PretrainSegConfig, out / "config.yaml") == _cfg()
    assert (out / "logs" / "version_0" / "metrics.csv").read_text().count("train/L_seg") >= 1

    messages.clear()
    pretrain_segmenter(tiny_labels, out, _cfg(steps=6), log=messages.append)
    assert any("resuming from step 4" in m for m in messages)
    assert torch.load(out / "checkpoints" / "last.ckpt", weights_only=False)["global_step"] == 6


def test_self_labels_add_confident_detections_that_no_motion_mask_covers(tmp_path):
    import numpy as np

    from opa.data import store
    from opa.segmenter.config import SelfTrainConfig
    from opa.segmenter.model import Detections
    from opa.segmenter.self_train import self_labels

    frames = [np.full((64, 64, 3), 90, np.uint8) for _ in range(4)]
    store.write_video(tmp_path, "v", frames, {"split": "train", "source": "test"})
    moving = np.zeros((64, 64), bool)
    moving[10:30, 10:30] = True
    images = [{"id": t + 1, "file_name": f"videos/v/frames/{t:05d}.png", "width": 64, "height": 64, "video": "v",
               "frame": t} for t in range(4)]
    base = {"info": {"description": "motion"}, "categories": [{"id": 1, "name": "object"}], "images": images,
            "annotations": [{"id": t + 1, "image_id": t + 1, "category_id": 1, "segmentation": store.encode_mask(moving),
                             "area": 400, "bbox": [10, 10, 20, 20], "iscrowd": 0} for t in range(4)]}

    def detect(batch):  # per frame: the moving object again, a static one, and an unsure one
        boxes = torch.tensor([[10.0, 10, 30, 30], [40, 40, 60, 60], [40, 5, 60, 20]])
        return [Detections(boxes=boxes, scores=torch.tensor([0.99, 0.9, 0.5]), masks=torch.ones(3, 28, 28),
                           features=torch.zeros(3, 256, 14, 14)) for _ in range(len(batch))]

    coco = self_labels(tmp_path, base, detect, 64, SelfTrainConfig(score=0.8, overlap=0.3, every=2), round_=1)
    assert [im["frame"] for im in coco["images"]] == [0, 2]  # only the self-labelled frames are kept
    by_source = {s: [a for a in coco["annotations"] if a["source"] == s] for s in ("motion", "self")}
    assert len(by_source["motion"]) == 2 and len(by_source["self"]) == 2  # the static object, once per frame
    assert all(a["bbox"][:2] == [40.0, 40.0] and abs(a["score"] - 0.9) < 1e-6 for a in by_source["self"])
    info = coco["info"]["self_training"]
    assert info["round"] == 2 and info["added"] == 2 and info["score"] == 0.8 and info["overlap"] == 0.3
    assert len({a["id"] for a in coco["annotations"]}) == 4
    # A bound on the frames labelled keeps them evenly spaced.
    from opa.segmenter.self_train import evenly_spaced
    assert evenly_spaced(list(range(10)), 4) == [0, 2, 5, 7] and evenly_spaced([1, 2], 4) == [1, 2]
    one = self_labels(tmp_path, base, detect, 64, SelfTrainConfig(score=0.8, overlap=0.3, every=2), round_=1, limit=1)
    assert [im["frame"] for im in one["images"]] == [0] and one["info"]["self_training"]["images"] == 1
    none = self_labels(tmp_path, base, detect, 64, SelfTrainConfig(every=2), round_=1, videos=["another"])
    assert none["images"] == [] and none["annotations"] == []  # train_videos: the others' frames only


def test_rounds_self_train_and_resume(tiny_labels, tmp_path):
    from opa.segmenter.config import SelfTrainConfig

    out = tmp_path / "seg"
    cfg = _cfg(rounds=2, viz=0, self_train=SelfTrainConfig(score=0.01, overlap=1.0, every=2, steps=2),
               curve_every=2, curve_frames=3, precision="32-true", eval_frames=5, curve_data=str(tiny_labels))
    report = pretrain_segmenter(tiny_labels, out, cfg, log=lambda m: None)
    ev = json.loads((out / "eval.json").read_text())
    assert [e["round"] for e in ev["rounds"]] == [1, 2] and [e["steps"] for e in ev["rounds"]] == [4, 2]
    for e in ev["rounds"]:
        assert set(e["after"]) >= {"all", "static", "moving"}
    assert ev["after"]["images"] == ev["rounds"][0]["after"]["images"] == 5  # eval_frames bounds the scoring
    labels = json.loads((out / "round2" / "labels_train.json").read_text())
    # Round 2 reads 2 steps x 2 frames: that many are labelled (of 15), from more than one video.
    assert len(labels["images"]) == 4 and len({im["video"] for im in labels["images"]}) > 1
    st = labels["info"]["self_training"]
    assert st["added"] == sum(a["source"] == "self" for a in labels["annotations"]) == ev["rounds"][1]["self_training"]["added"]
    assert (out / "segmenter.pt").read_bytes() == (out / "round2" / "segmenter.pt").read_bytes()
    assert report["mask_AP50"] == ev["after"]["all"]["mask"]["AP50"] == ev["rounds"][1]["mask_AP50"]
    assert report["motion_recall"] == ev["motion_recall"] == ev["rounds"][1]["motion_recall"]
    assert torch.load(out / "round2" / "checkpoints" / "last.ckpt", weights_only=False)["global_step"] == 2
    curve = json.loads((out / "round1" / "ap_curve.json").read_text())
    assert [p["step"] for p in curve["points"]] == [2, 4] and curve["frames"] == 3
    assert all(0 <= p["all"] <= 1 and p["seconds"] > 0 for p in curve["points"])
    # curve_data: another set scored alike (here the same one, so the same AP) and named in the file.
    assert all(p["other"] == p["all"] for p in curve["points"]) and curve["other"] == str(tiny_labels)

    messages = []  # finished rounds are not trained again
    pretrain_segmenter(tiny_labels, out, cfg, log=messages.append)
    assert sum("already trained" in m for m in messages) == 2 and not any("resuming" in m for m in messages)


@pytest.mark.native_bf16
def test_pretrain_under_bf16_autocast_trains_scores_and_draws_its_curve(tiny_labels, tmp_path):
    # configs/pretrain-seg-cpu.yaml trains under bf16 where the CPU has bfloat16 units: 2 steps, two frames scored.
    out = tmp_path / "seg"
    cfg = _cfg(steps=2, val_every=2, viz=0, eval_every=100, eval_frames=2, curve_every=2, curve_frames=2,
               precision="bf16-mixed")
    report = pretrain_segmenter(tiny_labels, out, cfg, log=lambda m: None)
    assert 0 <= report["mask_AP50"] <= 1
    assert torch.load(out / "checkpoints" / "last.ckpt", weights_only=False)["global_step"] == 2
    saved = torch.load(out / "segmenter.pt", weights_only=False)
    assert all(v.dtype == torch.float32 for v in saved["state_dict"].values() if v.is_floating_point())
    curve = json.loads((out / "ap_curve.json").read_text())
    assert [p["step"] for p in curve["points"]] == [2] and 0 <= curve["points"][0]["all"] <= 1


def test_a_time_budget_ends_each_round_at_its_share_instead_of_its_steps(tiny_labels, tmp_path):
    # The quickstart bounds pre-training in minutes: a machine without bfloat16 units is ~3 x slower a step.
    from opa.segmenter.config import SelfTrainConfig

    out = tmp_path / "seg"
    messages = []
    cfg = _cfg(rounds=2, viz=0, steps=10_000, max_minutes=0.02,
               self_train=SelfTrainConfig(score=0.01, overlap=1.0, every=2, steps=5_000))
    pretrain_segmenter(tiny_labels, out, cfg, log=messages.append)
    ev = json.loads((out / "eval.json").read_text())
    taken = [e["steps"] for e in ev["rounds"]]
    assert all(1 <= s < 1000 for s in taken), taken
    assert sum("min were spent at step" in m for m in messages) == 2
    assert (out / "segmenter.pt").read_bytes() == (out / "round2" / "segmenter.pt").read_bytes()


def test_augmented_pre_training_trains_on_the_augmented_frames_and_repeats(tiny_labels, tmp_path):
    from opa.data.augment import AugmentConfig

    def weights(name, **kw):
        pretrain_segmenter(tiny_labels, tmp_path / name, _cfg(steps=2, viz=0, eval_every=100, **kw), log=lambda m: None)
        return torch.load(tmp_path / name / "segmenter.pt", weights_only=False)["state_dict"]

    aug = AugmentConfig(flip=1.0, scale=0.25, brightness=0.4, hue=0.1)
    plain, once, again = weights("plain"), weights("aug", augment=aug), weights("aug2", augment=aug)
    assert all(torch.equal(once[k], again[k]) for k in once)
    assert any(not torch.equal(plain[k], once[k]) for k in plain if plain[k].is_floating_point())
    assert config_lib.load(PretrainSegConfig, tmp_path / "aug" / "config.yaml").augment == aug


def test_a_budgeted_schedule_ends_a_round_the_time_bound_stops_early_at_learning_rate_zero():
    # On a CPU without bfloat16 units the quickstart's second round stops at step 80-97 of 100, where a cosine over
    # the steps can still be at a fifth of its peak; over the budget it is at 0 when the time is spent.
    import types

    import lightning as L

    from opa.segmenter.pretrain import SegmenterModule

    def lr_at(schedule: str, step: int, spent: float) -> float:
        module = SegmenterModule(_cfg(schedule=schedule, steps=100, warmup_steps=10, max_minutes=2.0, lr=1e-3))
        timer = L.pytorch.callbacks.Timer(duration={"minutes": 2})
        timer.time_elapsed = lambda stage="train": spent * 120.0
        module._trainer = types.SimpleNamespace(callbacks=[timer])
        sched = module.configure_optimizers()["lr_scheduler"]["scheduler"]
        return 1e-3 * sched.lr_lambdas[0](step)

    assert lr_at("steps", 78, spent=1.0) > 0.1e-3  # the time is spent, the cosine is not
    assert lr_at("budget", 78, spent=1.0) == 0.0
    assert lr_at("budget", 78, spent=0.5) == lr_at("steps", 78, spent=0.5)  # the steps lead: as before
    assert lr_at("budget", 20, spent=0.5) < lr_at("steps", 20, spent=0.5)  # the time leads
    assert lr_at("budget", 5, spent=0.5) == lr_at("steps", 5, spent=0.5)  # warm-up counts steps only


def test_lr_end_is_where_the_cosine_ends_and_a_bad_one_is_refused():
    # The ceiling run's segmenter was best near step 500 of a 2000-step cosine, its learning rate still high.
    from opa.segmenter.pretrain import SegmenterModule

    def lr_at(step: int, **kw) -> float:
        module = SegmenterModule(_cfg(steps=100, warmup_steps=10, lr=1e-3, **kw))
        return 1e-3 * module.configure_optimizers()["lr_scheduler"]["scheduler"].lr_lambdas[0](step)

    assert lr_at(100) == 0.0
    assert lr_at(100, lr_end=0.5) == pytest.approx(0.5e-3)
    assert lr_at(55, lr_end=0.5) == pytest.approx(0.75e-3)  # half-way down the cosine
    assert lr_at(10, lr_end=1.0) == lr_at(100, lr_end=1.0) == pytest.approx(1e-3)  # held after warm-up
    assert lr_at(5, lr_end=0.5) == lr_at(5)  # warm-up is the same
    with pytest.raises(ValueError, match="lr_end"):
        _cfg(lr_end=1.5)


def test_a_self_training_round_with_nothing_to_learn_hands_on_the_last_segmenter(tiny_labels, tmp_path, monkeypatch):
    from opa.segmenter import self_train
    from opa.segmenter.config import SelfTrainConfig

    real = self_train.write_self_labels

    def found_nothing(labels, *args, **kwargs):  # round 1's segmenter finds no object and no frame has a motion mask
        info = real(labels, *args, **kwargs)
        coco = json.loads(labels.read_text())
        labels.write_text(json.dumps({**coco, "annotations": []}))
        return info

    monkeypatch.setattr(self_train, "write_self_labels", found_nothing)
    out, messages = tmp_path / "seg", []
    cfg = _cfg(rounds=3, viz=0, self_train=SelfTrainConfig(steps=2), precision="32-true", eval_frames=3)
    report = pretrain_segmenter(tiny_labels, out, cfg, log=messages.append)
    assert (out / "segmenter.pt").read_bytes() == (out / "round1" / "segmenter.pt").read_bytes()
    assert not (out / "round2" / "segmenter.pt").exists() and not (out / "round3").exists()
    assert sum("round 2 of 3 skipped" in m for m in messages) == 1
    ev = json.loads((out / "eval.json").read_text())
    assert [e["round"] for e in ev["rounds"]] == [1] and ev["skipped_rounds"][0]["round"] == 2
    assert report["mask_AP50"] == ev["rounds"][0]["mask_AP50"]

    messages.clear()  # run again: the skip is remembered, nothing is retrained
    pretrain_segmenter(tiny_labels, out, cfg, log=messages.append)
    assert sum("already trained" in m for m in messages) == 1 and sum("skipped" in m for m in messages) == 1


def test_the_same_seed_and_steps_give_the_same_segmenter_bit_for_bit(tiny_labels, tmp_path):
    # The presets bound pre-training by steps, so that a seed names one segmenter on a machine kind; a
    # round's time bound is only a safety net (here far away: it must not move the schedule, as the budget
    # schedule's time share would).
    from opa.segmenter.config import SelfTrainConfig

    cfg = _cfg(rounds=2, viz=0, steps=2, self_train=SelfTrainConfig(score=0.01, overlap=1.0, steps=1),
               precision="32-true", eval_frames=2, max_minutes=60.0)
    runs = [pretrain_segmenter(tiny_labels, tmp_path / name, cfg, log=lambda m: None) for name in ("a", "b")]
    a, b = (torch.load(tmp_path / name / "segmenter.pt", weights_only=True)["state_dict"] for name in ("a", "b"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert runs[0]["mask_AP50"] == runs[1]["mask_AP50"] and not any("cut_short" in e for e in runs[0]["rounds"])
    labels = [json.loads((tmp_path / name / "round2" / "labels_train.json").read_text())["annotations"]
              for name in ("a", "b")]
    assert labels[0] == labels[1]


def test_watching_a_pre_training_leaves_its_segmenter_as_it_would_be(tiny_labels, tmp_path):
    # Validating more often, or drawing the AP curve, is watching: the segmenter a seed names must not depend on it.
    # A validation pass that drew from the training's random numbers (its loader's seed, Mask R-CNN's samplers) or
    # folded the val frames into BatchNorm's statistics would make the quickstart's segmenter another than the preset's.
    runs = {"watched": _cfg(val_every=1, curve_every=1, curve_frames=2, viz=0, precision="32-true"),
            "unwatched": _cfg(val_every=4, viz=0, precision="32-true")}
    for name, cfg in runs.items():
        pretrain_segmenter(tiny_labels, tmp_path / name, cfg, log=lambda m: None)
    a, b = (torch.load(tmp_path / name / "segmenter.pt", weights_only=True)["state_dict"] for name in runs)
    assert a.keys() == b.keys()
    assert [k for k in a if not torch.equal(a[k], b[k])] == []
    # BatchNorm learnt its statistics from the training batches, every one of them, and from nothing else.
    tracked = {int(v) for k, v in a.items() if k.endswith("num_batches_tracked")}
    assert tracked == {4}
    assert json.loads((tmp_path / "watched" / "ap_curve.json").read_text())["points"]


def test_self_labels_are_found_at_the_training_size_where_detect_size_is_larger(tiny_labels, tmp_path, monkeypatch):
    """Round 2 trains at image_size on round 1's detections: they are found at image_size, not detect_size."""
    from dataclasses import replace

    from opa.segmenter import self_train
    from opa.segmenter.config import SelfTrainConfig
    from opa.segmenter.model import Segmenter
    from opa.segmenter.pretrain import detect_fn
    from opa.training.checkpoint import load_segmenter

    real, used = self_train.write_self_labels, {}

    def spy(labels, root, base, detect, *args, **kwargs):
        used["detect"] = detect
        return real(labels, root, base, detect, *args, **kwargs)

    monkeypatch.setattr(self_train, "write_self_labels", spy)
    out = tmp_path / "seg"
    cfg = _cfg(segmenter=replace(TINY_SEG, detect_size=96), rounds=2, steps=2, viz=0, precision="32-true",
               eval_frames=3, self_train=SelfTrainConfig(score=0.01, overlap=1.0, steps=1))
    pretrain_segmenter(tiny_labels, out, cfg, log=lambda m: None)
    round1 = load_segmenter(out / "round1" / "segmenter.pt")
    assert round1.cfg.detect_size == 96  # the segmenter handed on detects at detect_size
    images = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        labelled = used["detect"](images)
        at_64 = detect_fn(Segmenter(replace(round1.cfg, detect_size=None), round1.model))(images)
        at_96 = detect_fn(round1)(images)
    assert torch.allclose(labelled[0].features, at_64[0].features, atol=1e-5)
    assert not torch.allclose(labelled[0].features[0], at_96[0].features[0], atol=1e-3)
