"""Video and frame-folder input (PyAV for MP4/MOV/MKV, OpenCV for still frames)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from crossview.errors import InputError


@dataclass(frozen=True)
class VideoInfo:
    path: Path
    width: int
    height: int
    fps: float
    n_frames: int
    duration_s: float
    codec: str


def _open(path: Path):
    import av

    if not path.exists():
        raise InputError("file not found", path)
    if path.stat().st_size == 0:
        raise InputError("empty video file (0 bytes)", path)
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError, ValueError) as err:
        raise InputError(f"not a readable video ({err.__class__.__name__})", path) from None
    if not container.streams.video:
        container.close()
        raise InputError("no video stream", path)
    return container


def probe_video(path: str | Path) -> VideoInfo:
    """Size, rate and frame count; the count is exact (packets are demuxed, not decoded)."""
    import av

    path = Path(path)
    container = _open(path)
    try:
        stream = container.streams.video[0]
        fps = float(stream.average_rate or stream.guessed_rate or 0.0)
        n = int(stream.frames or 0)
        if n <= 0:
            n = sum(1 for p in container.demux(stream) if p.size > 0)
        # Decoding one frame proves the stream is not just a header.
        container.seek(0)
        try:
            next(container.decode(stream))
        except (StopIteration, av.error.FFmpegError):
            raise InputError("video has no decodable frame", path) from None
        ctx = stream.codec_context
        duration = n / fps if fps > 0 else 0.0
        return VideoInfo(path, int(ctx.width), int(ctx.height), fps, n, duration, str(ctx.name))
    finally:
        container.close()


def iter_video_frames(path: str | Path, stride: int = 1, max_frames: int | None = None
                      ) -> Iterator[tuple[int, float, np.ndarray]]:
    """(frame index, timestamp in s, BGR uint8 image) for every `stride`-th frame."""
    import av

    path = Path(path)
    container = _open(path)
    try:
        stream = container.streams.video[0]
        # decoded inline: FFmpeg's frame threads saved 0.3 ms of 1.4 per 512x320 frame, but
        # next to a busy thread (the tracker's background BA) the caller waited 34 ms per
        # frame for them
        stream.codec_context.thread_count = 1
        fps = float(stream.average_rate or stream.guessed_rate or 30.0)
        kept = 0
        try:
            for i, frame in enumerate(container.decode(stream)):
                if i % stride:
                    continue
                t = float(frame.time) if frame.time is not None else i / fps
                yield i, t, frame.to_ndarray(format="bgr24")
                kept += 1
                if max_frames is not None and kept >= max_frames:
                    break
        except av.error.FFmpegError as err:
            raise InputError(f"video is corrupt after frame {kept} ({err.__class__.__name__})", path) from None
    finally:
        container.close()


def read_frame(path: str | Path) -> np.ndarray:
    """One still frame (BGR uint8); `InputError` when it does not decode."""
    import cv2

    path = Path(path)
    if not path.exists():
        raise InputError("file not found", path)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError("not a readable image", path)
    return img


def write_video(path: str | Path, frames: Iterator[np.ndarray] | list[np.ndarray], fps: float = 30.0,
                crf: int = 22) -> Path:
    """H.264 MP4 from BGR frames (the synthetic city's ground video), atomically.
    Even width and height (YUV 4:2:0); the same frames always give the same file."""
    import av
    import cv2
    from fractions import Fraction

    from crossview.io.atomic import atomic_path

    with atomic_path(path) as tmp:
        container = av.open(str(tmp), mode="w", format="mp4")
        stream = None
        try:
            for i, img in enumerate(frames):
                if stream is None:
                    stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
                    stream.width, stream.height = img.shape[1], img.shape[0]
                    stream.pix_fmt = "yuv420p"
                    # mbtree off: x264's AVX-512 macroblock-tree code reads heap memory it never
                    # wrote, so the first GOP's bitstream followed whatever the process's heap
                    # held (the synthetic video differed between generations of the same
                    # frames). Without it crf 23 loses 0.8 dB; crf 22 gives it back, same size.
                    stream.options = {"crf": str(crf), "preset": "veryfast", "mbtree": "0"}
                    stream.codec_context.thread_count = 1
                # OpenCV converts to YUV 4:2:0, not PyAV: its swscale bgr24 -> yuv420p path gave
                # different bitstreams for the same frames run to run, so two `crossview synth`
                # runs wrote different videos and the ground results tracked on them differed
                frame = av.VideoFrame.from_ndarray(cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2YUV_I420),
                                                   format="yuv420p")
                frame.pts = i
                for packet in stream.encode(frame):
                    container.mux(packet)
            if stream is not None:
                for packet in stream.encode():
                    container.mux(packet)
        finally:
            container.close()
    return Path(path)
