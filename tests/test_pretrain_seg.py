"""opa pretrain-seg: trains on pseudo labels, scores against ground truth, resumes."""
from __future__ import annotations

import json

import torch

from opa import config as config_lib
from opa.segmenter import SegmenterConfig
from opa.training.pretrain_seg import PretrainSegConfig, pretrain_segmenter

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
    assert len(list((out / "viz").glob("detections_*.png"))) == 2 and (out / "viz" / "index.html").is_file()
    assert config_lib.load(PretrainSegConfig, out / "config.yaml") == _cfg()
    assert (out / "logs" / "version_0" / "metrics.csv").read_text().count("train/L_seg") >= 1

    messages.clear()
    pretrain_segmenter(tiny_labels, out, _cfg(steps=6), log=messages.append)
    assert any("resuming from step 4" in m for m in messages)
    assert torch.load(out / "checkpoints" / "last.ckpt", weights_only=False)["global_step"] == 6
