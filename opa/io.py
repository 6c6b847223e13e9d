"""Atomic file writes and image I/O shared by every stage.

Every file opa writes goes to a temporary name in the same folder and is then
renamed over the target, so an interrupted job never leaves a half-written
file that a resumed job would trust.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Callable

import cv2
import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    return _atomic_write(path, lambda f: f.write(data))


def atomic_torch_save(obj: Any, path: str | Path, wrap: Callable[[BinaryIO], Any] | None = None) -> Path:
    """``torch.save`` to a temporary name beside ``path``, synced to disk, then renamed over it.

    A process killed at any moment leaves ``path`` as it was (only a ``.NAME.*.tmp`` file behind,
    which :func:`remove_partial_writes` clears). ``wrap`` may wrap the open file (a test's hook).
    """
    import torch

    def write(f: BinaryIO) -> None:
        torch.save(obj, wrap(f) if wrap is not None else f)
        f.flush()
        os.fsync(f.fileno())

    return _atomic_write(path, write)


def remove_partial_writes(folder: str | Path, pattern: str = "*") -> None:
    """Delete the temporary files that killed atomic writes of files named ``pattern`` left in ``folder``."""
    for stale in Path(folder).glob(f".{pattern}.*.tmp"):
        stale.unlink(missing_ok=True)


def _atomic_write(path: str | Path, write: Callable[[BinaryIO], Any]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        # mkstemp makes the file private (0600); give it the mode any new file would have.
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: Any, indent: int | None = 1) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=indent) + "\n")


def read_json(path: str | Path) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from err


def encode_png(rgb: np.ndarray) -> bytes:
    """PNG bytes of an RGB (H, W, 3) or grey (H, W) uint8 array; deterministic."""
    if rgb.ndim == 3:
        rgb = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", rgb)
    if not ok:
        raise ValueError("could not encode PNG")
    return buf.tobytes()


def write_image(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB uint8 image atomically; the format follows the suffix (.png, .jpg)."""
    path = Path(path)
    if path.suffix.lower() == ".png":
        return atomic_write_bytes(path, encode_png(rgb))
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb
    ok, buf = cv2.imencode(path.suffix, bgr)
    if not ok:
        raise ValueError(f"{path}: could not encode image")
    return atomic_write_bytes(path, buf.tobytes())


def read_image(path: str | Path) -> np.ndarray:
    """An image file as RGB uint8 (H, W, 3); a clear error when it cannot be read."""
    path = Path(path)
    data = np.fromfile(str(path), dtype=np.uint8) if path.exists() else None
    if data is None:
        raise FileNotFoundError(f"{path}: no such image")
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def commit_dir(tmp: Path, final: Path) -> None:
    """Move a fully written folder into place; a stale target is replaced."""
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)


_MAGIC = [(b"\x89PNG", "a PNG image"), (b"\xff\xd8\xff", "a JPEG image"), (b"GIF8", "a GIF image"),
          (b"BM", "a BMP image"), (b"\x1aE\xdf\xa3", "a Matroska/WebM video"), (b"%PDF", "a PDF document"),
          (b"\x1f\x8b", "a gzip file"), (b"\x93NUMPY", "a NumPy array file")]


def read_torch_file(path: str | Path, wanted: str, map_location: str = "cpu") -> Any:
    """``torch.load`` of ``path``; a file torch cannot read is a ValueError saying what the file is instead."""
    import torch  # here, not at the top: image and JSON I/O need no torch

    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(16)
    is_zip = head.startswith(b"PK\x03\x04")  # torch.save's format since 1.6
    try:
        return torch.load(path, map_location=map_location, weights_only=True, mmap=is_zip)
    except Exception as err:  # noqa: BLE001 - whatever torch says, the user gets one line about the file
        said = first_sentence(err)
        what = _sniff(head)
        if what is None and "unsupported global" in str(err).lower():
            what = "a pickle of Python objects beyond weights and plain data, which opa does not unpickle"
        elif what is None and is_zip:
            what = f"a damaged or truncated file (torch.load: {said})"
        raise ValueError(f"{path}: {what or f'not a torch file (torch.load: {said})'}, not {wanted}") from None


def _sniff(head: bytes) -> str | None:
    if not head:
        return "an empty file"
    for magic, what in _MAGIC:
        if head.startswith(magic):
            return what
    if head[4:8] == b"ftyp":
        return "an MP4/MOV video"
    if head.startswith(b"RIFF"):
        return "a RIFF file (AVI, WAV or WebP)"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return None
    return "a text file" if all(c.isprintable() or c in "\r\n\t" for c in text) else None


def first_sentence(err: BaseException) -> str:
    text = (str(err).strip().splitlines() or [type(err).__name__])[0]
    return text.split(". ")[0][:200]
