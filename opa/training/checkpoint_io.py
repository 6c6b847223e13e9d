"""Lightning checkpoints written atomically, in the checkpoint's own folder.

Lightning's ``TorchCheckpointIO`` writes through an fsspec transaction: a temporary file in the
system temp folder, moved over the checkpoint at the end. When that folder is on another file
system than the run (a local ``/tmp``, runs on a network disk, as on most clusters) the move is a
copy, so a job killed during it leaves a truncated ``last.ckpt`` that ``--resume`` would then read,
and the temporary file (hundreds of MB) stays in ``/tmp``. Here the checkpoint goes to a temporary
name beside it, is synced to disk, and is renamed over the old one: at every moment the checkpoint
on disk is a whole one, the previous or the new.

``OPA_TEST_CHECKPOINT_PAUSE=SECONDS`` (for the fault test) pauses each write for that long once its
first MiB is on disk, so that a test can kill the process in the middle of writing a checkpoint.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any, BinaryIO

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
