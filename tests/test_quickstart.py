"""opa quickstart: every stage runs, writes the report and table, and a second run skips finished work."""
from __future__ import annotations

import json
import os

from opa import config as config_lib
from opa.cli import main
from opa.runtime import bf16_native
from opa.quickstart import QuickstartConfig

TINY_SEG = "{backbone: resnet18, init: none, image_size: 64, proposals_detect: 50, rois_per_image: 32}"
TINY = [
    "simulate.videos=5", "simulate.frames=12", "simulate.size=64", "simulate.max_height=3", "simulate.seed=3",
    "simulate.splits=0.6,0.2,0.2", "simulate.workers=1", "pseudo_label.size=64",
    f"pretrain.segmenter={TINY_SEG}", "pretrain.steps=2", "pretrain.batch_size=2", "pretrain.viz=1",
    "pretrain.self_train.steps=1",
    f"train.model.segmenter={TINY_SEG}", "train.model.generator.hourglass_features=8", "train.model.entities=3",
    "train.clips.size=64", "train.val_clips.size=64", "opa_steps=2", "oracle_steps=2", "nofactor_steps=2",
    "simvp_steps=2", "train.batch_size=2",
    "evaluate.clips.size=64", "evaluate.samples=1", "pseudo_label_viz=1",
    "unseen.videos=2", "unseen.frames=12", "unseen.size=64", "unseen.max_height=3", "unseen.workers=1",
    "train.staged.epoch_steps=2", "train.staged.batch_size=2",
]


def test_quickstart_runs_every_stage_then_skips_them(tmp_path, capsys):
    out = tmp_path / "qs"
    assert main(["quickstart", "--out", str(out), *TINY]) == 0
    first = capsys.readouterr()
    for stage in ("simulate", "pseudo-label", "pre-train the segmenter", "train opa ", "train opa-oracle",
                  "train nofactor ", "train nofactor-gt", "train simvp", "evaluate", "report"):
        assert stage in first.err, stage
    for ev in ("eval-test", "eval-unseen"):  # the training look's test split, and a look never trained on
        report = json.loads((out / "runs" / "opa" / ev / "metrics.json").read_text())
        assert list(report["models"]) == ["opa", "copy-last", "opa-oracle", "nofactor", "nofactor-gt", "simvp",
                                          "gt-shift", "gt-shift-inpaint", "gt-shift-fill"]
    assert json.loads((out / "data-unseen" / "manifest.json").read_text())["videos"][0]["name"].startswith("blocks-unseen")
    assert (out / "runs" / "opa" / "cache").is_dir()  # OPA trained staged
    assert "a look training never saw" in first.out
    assert (out / "report.html").is_file() and "copy-last" in (out / "metrics.md").read_text()
    assert "nofactor-gt" in first.out  # the table is printed
    # Which kind of machine made the timings: with bfloat16 units or without (the numbers differ by kind).
    ran = json.loads((out / "quickstart.json").read_text())["runs"][0]
    assert ran["machine"]["cpu_bf16_units"] == bf16_native("cpu") and ran["machine"]["cores"] == os.cpu_count()
    assert set(ran["seconds"]) >= {"simulate", "pretrain_seg", "train_opa", "report"} and ran["total_s"] > 0
    cfg = config_lib.load(QuickstartConfig, out / "quickstart.yaml")
    assert cfg.pretrain.steps == 2 and cfg.train.model.entities == 3  # the resolved config is kept

    assert main(["quickstart", "--out", str(out), *TINY]) == 0
    again = capsys.readouterr().err
    assert again.count("done already") == 8  # segmenter, five trainings, two evaluations
    assert "already complete" in again  # simulation resumed, nothing re-rendered
