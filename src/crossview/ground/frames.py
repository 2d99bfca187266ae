"""Frames of the ground input (videos or a frame folder) with the checks that mark
a frame unusable before it reaches the tracker: black, frozen (identical to the
previous one), or too little texture for features."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from crossview.errors import InputError

NOMINAL_FPS = 30.0          # frame folders carry no rate: timestamps are index / this


@dataclass
class Frame:
    index: int              # global 0-based index over all inputs (COLMAP image id - 1)
    time: float             # s, as the video's presentation time
    bgr: np.ndarray | None  # None: the file did not decode
    source: str


def frame_problem(gray: np.ndarray, prev: np.ndarray | None) -> str | None:
    """Why a frame cannot be tracked, or None."""
    if float(gray.mean()) < 8 or float(gray.std()) < 2:
        return "black or blank frame"
    if prev is not None and prev.shape == gray.shape:
        # H.264 re-encodes a frozen frame with a little noise: compare a thumbnail
        d = np.abs(gray[::8, ::8].astype(np.int16) - prev[::8, ::8].astype(np.int16))
        if float(d.mean()) < 0.25:
            return "frozen frame (same as the previous one)"
    return None


def iter_frames(videos: list[Path], frames: list[Path], stride: int = 1,
                max_frames: int | None = None, log=None) -> Iterator[Frame]:
    """All frames in order: videos one after the other (time continues across them),
    else the frame folder. A video that does not decode raises InputError only when
    nothing at all could be read; otherwise it is reported and skipped."""
    from crossview.io.video import iter_video_frames, probe_video, read_frame

    n = 0
    t_offset = 0.0
    if videos:
        errors = []
        for path in videos:
            try:
                probe_video(path)
                t_last = 0.0
                for i, t, img in iter_video_frames(path, stride=1):
                    t_last = t
                    if i % stride:
                        continue
                    yield Frame(n, t_offset + t, img, path.name)
                    n += 1
                    if max_frames is not None and n >= max_frames:
                        return
                t_offset += t_last + 1.0 / NOMINAL_FPS
            except InputError as err:
                errors.append(err)
                if log is not None:
                    log.warning("%s", err.line())
        if n == 0 and errors:
            raise errors[0]
        return
    for k, path in enumerate(frames[::stride]):
        try:
            img = read_frame(path)
        except InputError as err:
            if log is not None:
                log.warning("%s: frame not registered", err.line())
            img = None
        yield Frame(n, n / NOMINAL_FPS, img, path.name)
        n += 1
        if max_frames is not None and n >= max_frames:
            return
