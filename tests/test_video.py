"""The one video module (kinrt_edge/data/video.py): real PyAV H.264 encoding and decoding."""

import av
import numpy as np
import pytest

from kinrt_edge.data.video import VideoError, read_video, video_info, write_video


def moving_square(n=24, h=48, w=64):
    frames = np.zeros((n, h, w, 3), np.uint8)
    for i in range(n):
        frames[i] = (40 + 5 * i, 90, 160)
        frames[i, 10:26, 2 * i : 2 * i + 16] = 230  # something moves, so frames differ
    return frames


def test_written_video_is_browser_h264_with_every_frame(tmp_path):
    frames = moving_square()
    path = write_video(tmp_path / "v.mp4", frames, fps=20)
    info = video_info(path)
    assert (info.codec, info.pix_fmt) == ("h264", "yuv420p")
    assert (info.frames, info.height, info.width, info.fps) == (24, 48, 64, 20.0)
    with av.open(str(path)) as container:  # frame i at i / fps exactly: LeRobot looks frames up by timestamp
        stream = container.streams.video[0]
        times = [float(f.pts * stream.time_base) for f in container.decode(stream)]
    assert times == pytest.approx([i / 20 for i in range(24)], abs=1e-9)
    decoded = read_video(path)
    assert decoded.shape == frames.shape and decoded.dtype == np.uint8
    err = np.abs(decoded.astype(int) - frames)
    assert err.mean() < 3 and np.percentile(err, 99) < 30  # lossy, but the same pictures
    assert np.abs(decoded[5].astype(int) - frames[6]).mean() > 3 * err.mean()  # and each frame in its place


def test_a_time_range_selects_exactly_those_frames(tmp_path):
    frames = moving_square()
    path = write_video(tmp_path / "v.mp4", frames, fps=20, gop=5)
    part = read_video(path, 10 / 20, 17 / 20)
    assert len(part) == 7
    assert np.abs(part.astype(int) - frames[10:17]).mean() < 3


def test_odd_sizes_and_unwritable_paths_are_refused(tmp_path):
    with pytest.raises(VideoError, match="even width and height"):
        write_video(tmp_path / "odd.mp4", np.zeros((2, 15, 16, 3), np.uint8), fps=10)
    with pytest.raises(VideoError, match="cannot write"):
        write_video(tmp_path / "no" / "such" / "dir" / "v.mp4", np.zeros((2, 16, 16, 3), np.uint8), fps=10)
    with pytest.raises(VideoError, match="missing"):
        read_video(tmp_path / "none.mp4")
