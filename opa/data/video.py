"""Reading frames: video files decoded with PyAV one frame at a time, and folders of frame images."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Iterator

import av
import numpy as np

from opa.io import read_image

VIDEO_EXTS = {".mp4", ".avi", ".mov", ".webm", ".mkv"}
IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp"}

Log = Callable[[str], None]
Frames = Iterator[tuple[int, np.ndarray]]  # (original frame index, RGB uint8 frame)


def _decoded(container: Any, every: int, path: Path, log: Log) -> Frames:
    """Frames of an open PyAV container, decoded one at a time; closes it when done.

    Says so when fewer frames decode than the container declares (a truncated
    file whose index survived ends early without any decoding error).
    """
    declared = container.streams.video[0].frames  # 0 where the container does not say
    count = 0
    try:
        for i, frame in enumerate(container.decode(video=0)):
            count = i + 1
            if i % every == 0:
                yield i, frame.to_ndarray(format="rgb24")
    finally:
        container.close()
    if declared and count < declared:
        log(f"{path}: only {count} of the {declared} frames its container declares could be decoded (truncated file?)")


def count_video_frames(path: Path) -> int:
    """Frames of a video file, counted from its packets without decoding them."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return sum(1 for packet in container.demux(stream) if packet.size)


def open_video(path: Path, every: int, log: Log) -> tuple[float | None, Frames]:
    """(fps, frames) of a video file; raises if PyAV cannot open it or it has no video stream."""
    container = av.open(str(path))
    try:
        stream = container.streams.video[0]
    except IndexError:
        container.close()
        raise ValueError("no video stream") from None
    stream.thread_type = "AUTO"
    fps = float(stream.average_rate) if stream.average_rate else None
    return fps, _decoded(container, every, path, log)


def read_images(paths: list[Path], every: int) -> Frames:
    """Every k-th image as RGB (grey and RGBA become RGB); skipped files are never read."""
    for i in range(0, len(paths), every):
        yield i, read_image(paths[i])
