"""Lightning plumbing shared by the segmenter's pre-training and OPA's training.

Atomic checkpoints (:class:`AtomicCheckpointIO`). Lightning checkpoints written atomically, in the checkpoint's own folder.

Lightning's ``TorchCheckpointIO`` writes through an fsspec transaction: a temporary file in the
system temp folder, moved over the checkpoint at the end. When that folder is on another file
system than the run (a local ``/tmp``, runs on a network disk, as on most clusters) the move is a
copy, so a job killed during it leaves a truncated ``last.ckpt`` that ``--resume`` would then read,
and the temporary file (hundreds of MB) stays in ``/tmp``. Here the checkpoint goes to a temporary
name beside it, is synced to disk, and is renamed over the old one: at every moment the checkpoint
on disk is a whole one, the previous or the new.

``OPA_TEST_CHECKPOINT_PAUSE=SECONDS`` (for the fault test) pauses each write for that long once its
first MiB is on disk, so that a test can kill the process in the middle of writing a checkpoint.

Quiet runs (:func:`lightning_log`). Lightning's own chatter goes to a run's log file, not the user's terminal.

Around every fit Lightning prints lines written for its own users rather than ours: which
accelerators it found, an advertising tip for its cloud logger, why fit stopped, deprecation
warnings raised inside its own code (about the torch APIs it calls, nothing a user of opa can
change) and "Found N module(s) in eval mode" (parts of OPA's segmenter are in eval mode on
purpose: the frozen batch norms, the target detections on future frames). :func:`lightning_log`
sends exactly these to a file for the duration of a run (``OUT/logs/lightning.log``, appended
to by every session). Everything else keeps reaching the terminal as before: the project's own
lines, the progress bar, Lightning's log warnings and errors, every warning raised outside
Lightning's code (torch's, torchvision's, the project's own), and Lightning's warnings about a
user's setup other than the eval-mode one.
"""
from __future__ import annotations

import logging
import os
import re
import sys
import time
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO, Iterator

import lightning
from lightning.pytorch.plugins.io import TorchCheckpointIO

from opa.io import atomic_torch_save, remove_partial_writes

PAUSE_ENV = "OPA_TEST_CHECKPOINT_PAUSE"


class AtomicCheckpointIO(TorchCheckpointIO):
    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any | None = None) -> None:
        if storage_options is not None or "://" in str(path):
            return super().save_checkpoint(checkpoint, path, storage_options)  # remote storage: Lightning's own way
        path = Path(path)
        remove_partial_writes(path.parent, "*.ckpt")  # what a killed earlier write left
        pause = float(os.environ.get(PAUSE_ENV) or 0)
        atomic_torch_save(checkpoint, path, wrap=(lambda f: _PausingWriter(f, pause, path)) if pause > 0 else None)


class _PausingWriter:
    """A file that stops for ``pause`` seconds once a MiB is written (flushed first, so it is on disk)."""

    def __init__(self, f: BinaryIO, pause: float, path: Path):
        self.f, self.pause, self.path, self.written, self.paused = f, pause, path, 0, False

    def write(self, data: Any) -> int:
        n = self.f.write(data)
        self.written += n
        if not self.paused and self.written >= 1 << 20:
            self.paused = True
            self.f.flush()
            print(f"{PAUSE_ENV}: paused writing {self.path} after {self.written} bytes", file=sys.stderr, flush=True)
            time.sleep(self.pause)
        return n

    def flush(self) -> None:
        self.f.flush()


# Lightning's two loggers: every rank_zero_info line (accelerators, the tip, "fit stopped") goes through them.
LOGGERS = ("lightning.pytorch", "lightning.fabric")
_PACKAGE = str(Path(lightning.__file__).resolve().parent)
# Lightning's warnings, beside the deprecations raised in its own code, that the project causes on purpose.
_ON_PURPOSE = (re.compile(r"Found \d+ module\(s\) in eval mode"),)


def is_lightning_chatter(message: Warning | str, category: type[Warning], filename: str) -> bool:
    """A warning that Lightning raises about its own internals, or about a choice the project makes on purpose."""
    try:
        inside = str(Path(filename).resolve()).startswith(_PACKAGE)
    except (OSError, ValueError):
        inside = False
    if not inside:
        return False  # raised in the project's (or torch's) code, or attributed to the caller of a Lightning API
    if issubclass(category, (DeprecationWarning, FutureWarning)):
        return True
    text = str(message)
    return any(p.search(text) for p in _ON_PURPOSE)


@contextmanager
def lightning_log(path: str | Path) -> Iterator[Path]:
    """While inside: Lightning's info lines and its internal warnings are appended to ``path``, not printed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    to_file = logging.FileHandler(path, encoding="utf-8")
    to_file.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s: %(message)s"))
    to_terminal = logging.StreamHandler(sys.stderr)  # Lightning's log warnings and errors are still the user's
    to_terminal.setLevel(logging.WARNING)
    saved = []
    for name in LOGGERS:
        logger = logging.getLogger(name)
        saved.append((logger, logger.handlers[:], logger.propagate))
        logger.handlers = [to_file, to_terminal]
        logger.propagate = False
    # catch_warnings restores showwarning (and the filters) on the way out, as it found them.
    with warnings.catch_warnings():
        shown = warnings.showwarning

        def show(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001
            if is_lightning_chatter(message, category, filename):
                with path.open("a", encoding="utf-8") as f:
                    f.write(warnings.formatwarning(message, category, filename, lineno, line))
            else:
                shown(message, category, filename, lineno, file, line)

        warnings.showwarning = show
        try:
            yield path
        finally:
            for logger, handlers, propagate in saved:
                logger.handlers = handlers
                logger.propagate = propagate
            to_file.close()
