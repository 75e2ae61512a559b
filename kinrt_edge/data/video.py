"""MP4 video through PyAV: the one H.264 writer and the one reader of the project.

Written as H.264 in yuv420p with ``+faststart`` (the index first), which every browser plays; frame ``i``
has the timestamp ``i / fps`` exactly (encoder time base 1/fps, rescaled exactly by the muxer), which LeRobot relies on when it looks frames up
by timestamp. Used by the ``--record`` video, ``collect --format lerobot`` and the LeRobot reader.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from kinrt_edge.core.errors import KinRTError

CODEC = "libx264"  # PyAV's wheels carry FFmpeg with libx264
PIX_FMT = "yuv420p"  # 4:2:0, the only H.264 layout browsers decode


class VideoError(KinRTError):
    """A video cannot be written or read, or is not what it should be."""


@dataclass(frozen=True)
class VideoInfo:
    codec: str
    pix_fmt: str
    width: int
    height: int
    fps: float
    frames: int  # decoded frames (counted, not the container's estimate)
    duration_s: float


def _rate(fps: float) -> Fraction:
    rate = Fraction(fps).limit_denominator(1001)
    if rate <= 0:
        raise VideoError(f"a video needs a positive frame rate, got {fps}")
    return rate


class VideoWriter:
    """Frames in (uint8 HxWx3 RGB), an H.264 yuv420p MP4 out. Opened at construction, so a path that cannot be
    written fails before any work; ``close()`` finishes the file (flushes the encoder, writes the index)."""

    def __init__(self, path: str | os.PathLike, fps: float, width: int, height: int, *, crf: int = 20, gop: int | None = None):
        if width % 2 or height % 2 or width < 2 or height < 2:
            raise VideoError(f"yuv420p video needs an even width and height, got {width}x{height}")
        self.path, self.width, self.height = Path(path), int(width), int(height)
        self.rate = _rate(fps)
        if not self.path.parent.is_dir() or not os.access(self.path.parent, os.W_OK):  # FFmpeg opens the file only at the first frame
            raise VideoError(f"cannot write a video at {self.path} (its folder is missing or read-only); choose a path you can write to")
        try:
            self._container = av.open(str(self.path), "w", format="mp4", options={"movflags": "+faststart"})
        except (OSError, av.FFmpegError) as err:
            raise VideoError(f"cannot write a video at {self.path} ({err}); choose a path you can write to") from None
        stream = self._container.add_stream(CODEC, rate=self.rate)
        stream.width, stream.height, stream.pix_fmt = self.width, self.height, PIX_FMT
        stream.options = {"crf": str(crf)}
        if gop is not None:
            stream.codec_context.gop_size = int(gop)  # a key frame every gop frames: seeking into a long video stays cheap
        self._stream = stream
        self.frames = 0

    def write(self, frame: np.ndarray) -> None:
        if frame.dtype != np.uint8 or frame.shape != (self.height, self.width, 3):
            raise VideoError(
                f"{self.path.name}: frames must be uint8 ({self.height}, {self.width}, 3) RGB, got {frame.dtype} {frame.shape}"
            )
        video_frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        video_frame.pts = self.frames  # in the encoder's time base, 1/fps: frame i at i / fps exactly
        for packet in self._stream.encode(video_frame):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        if self._container is None:
            return
        try:
            for packet in self._stream.encode():  # flush the frames the encoder still holds (B-frames, lookahead)
                self._container.mux(packet)
        finally:
            self._container.close()
            self._container = None

    def abort(self) -> None:
        """Close without caring about the file (it is about to be deleted)."""
        try:
            self.close()
        except Exception:  # the error being handled is the one to report
            pass

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_video(path: str | os.PathLike, frames: np.ndarray, fps: float, **options) -> Path:
    """Write (N, H, W, 3) uint8 frames as one video."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or len(frames) == 0:
        raise VideoError(f"write_video needs (N, H, W, 3) frames with N >= 1, got shape {frames.shape}")
    with VideoWriter(path, fps, frames.shape[2], frames.shape[1], **options) as writer:
        for frame in frames:
            writer.write(frame)
    return Path(path)


def read_video(
    path: str | os.PathLike, start_s: float = 0.0, end_s: float | None = None, transform: Callable[[np.ndarray], np.ndarray] | None = None
) -> np.ndarray:
    """Decoded RGB frames (N, H, W, 3) uint8 whose timestamps lie in [start_s, end_s) (end None: to the end).

    Timestamps are compared with half a frame's slack, so a concatenated file's episode boundaries
    (LeRobot v3.0: ``from_timestamp``/``to_timestamp``) select exactly that episode's frames. ``transform`` is
    applied to each frame as it is decoded (a resize: a long 640x480 episode never sits in memory at full size)."""
    path = Path(path)
    if not path.is_file():
        raise VideoError(f"video {path} is missing")
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            rate = stream.average_rate or stream.base_rate or 30
            slack = 0.5 / float(rate)
            if start_s > slack:  # jump to the key frame before start instead of decoding from the top
                container.seek(int((start_s - slack) / stream.time_base), stream=stream, backward=True, any_frame=False)
            frames = []
            for frame in container.decode(stream):
                t = float(frame.pts * stream.time_base) if frame.pts is not None else float(frame.time)
                if t < start_s - slack:
                    continue
                if end_s is not None and t >= end_s - slack:
                    break
                image = frame.to_ndarray(format="rgb24")
                frames.append(image if transform is None else transform(image))
    except (OSError, av.FFmpegError, IndexError) as err:
        raise VideoError(f"cannot read the video {path} ({type(err).__name__}: {err})") from None
    if not frames:
        raise VideoError(f"video {path} has no frames between {start_s:.3f} s and {end_s} s")
    return np.stack(frames)


def video_info(path: str | os.PathLike) -> VideoInfo:
    """Codec, pixel format, size, rate and the number of frames actually decoded."""
    path = Path(path)
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            frames = sum(1 for _ in container.decode(stream))
            rate = float(stream.average_rate or stream.base_rate or 0)
            duration = float(stream.duration * stream.time_base) if stream.duration is not None else frames / rate if rate else 0.0
            return VideoInfo(
                codec=stream.codec_context.name,
                pix_fmt=stream.codec_context.pix_fmt or "",
                width=stream.codec_context.width,
                height=stream.codec_context.height,
                fps=rate,
                frames=frames,
                duration_s=duration,
            )
    except (OSError, av.FFmpegError, IndexError) as err:
        raise VideoError(f"cannot read the video {path} ({type(err).__name__}: {err})") from None
