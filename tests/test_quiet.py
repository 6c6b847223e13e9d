"""The terminal of a run shows the project's lines, not Lightning's tips and internal warnings (those go to the
run's log file, OUT/logs/lightning.log)."""
from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import lightning
import pytest
from lightning.pytorch.utilities.warnings import PossibleUserWarning

from opa.engine import lightning_log

TINY = Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"
# What Lightning prints around a fit, for its own users: none of it may reach an opa user's terminal.
CHATTER = ("Tip:", "litlogger", "in eval mode", "is deprecated", "GPU available", "TPU available", "`Trainer.fit` stopped")


def test_opa_train_terminal_has_the_project_lines_and_no_lightning_chatter(tiny_labels, tmp_path):
    out = tmp_path / "run"
    # A process of its own: its stdout and stderr are exactly what a user's terminal shows (no pytest capture).
    # Without --segmenter the segmenter is pre-trained first, so both Lightning loops run.
    run = subprocess.run([sys.executable, "-m", "opa.cli", "train", str(tiny_labels), "--config", str(TINY),
                          "--out", str(out)], capture_output=True, text=True, timeout=600)
    terminal = run.stdout + run.stderr
    assert run.returncode == 0, terminal
    for line in CHATTER:
        assert line not in terminal, f"{line!r} reached the terminal:\n{terminal}"
    for line in ("no --segmenter given: pre-training it first", "after training (test)", "caching detections",
                 "stage 2 (joint training)", "last val MSE", "checkpoints in"):
        assert line in terminal, f"{line!r} missing from the terminal:\n{terminal}"
    logs = [(out / where / "logs" / "lightning.log").read_text() for where in ("pretrain-seg", ".")]
    assert all("litlogger" in text and "GPU available" in text for text in logs)
    # Pre-training trains every module in train mode, BatchNorm included, however it was scored before: Lightning
    # keeps the modes it finds and says so in this line (a frozen segmenter in OPA's training is in eval mode on purpose).
    assert "in eval mode" not in logs[0]


def test_only_lightnings_own_warnings_go_to_the_file(tmp_path):
    inside = str(Path(lightning.__file__).parent / "pytorch" / "loops" / "fit_loop.py")
    log = tmp_path / "logs" / "lightning.log"
    with warnings.catch_warnings(record=True) as shown:
        warnings.simplefilter("always")
        with lightning_log(log):
            warnings.warn_explicit("Found 3 module(s) in eval mode at the start of training.", PossibleUserWarning,
                                   inside, 1)
            warnings.warn_explicit("`x` is deprecated, use `y`", FutureWarning, inside, 2)
            warnings.warn_explicit("The dataloader does not have many workers", PossibleUserWarning, inside, 3)
            warnings.warn("opa's own warning", UserWarning)
            warnings.warn("a deprecation raised in the project's code", DeprecationWarning)
    messages = [str(w.message) for w in shown]
    # Lightning's warnings about a user's setup, and every warning raised outside Lightning, are still shown.
    assert messages == ["The dataloader does not have many workers", "opa's own warning",
                        "a deprecation raised in the project's code"]
    text = log.read_text()
    assert "in eval mode" in text and "is deprecated" in text and "opa's own" not in text


def test_lightning_log_restores_what_it_found(tmp_path):
    import logging

    before = [(logging.getLogger(n).handlers[:], logging.getLogger(n).propagate)
              for n in ("lightning.pytorch", "lightning.fabric")]
    shown = warnings.showwarning
    with pytest.raises(RuntimeError):
        with lightning_log(tmp_path / "lightning.log"):
            raise RuntimeError("a run that fails")
    assert warnings.showwarning is shown
    assert [(logging.getLogger(n).handlers, logging.getLogger(n).propagate)
            for n in ("lightning.pytorch", "lightning.fabric")] == before
