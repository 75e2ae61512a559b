"""Video of a simulated run, made off the control loop.

The loop only copies the physics state (a few hundred floats) into a queue;
a background thread owns its own MjData and renderer, re-renders the three
cameras side by side with the task and step drawn on, and encodes the frames
as H.264 in yuv420p, which browsers play (`kinrt_edge.data.video`, PyAV). A full
queue drops the frame (counted in ``dropped``) instead of ever blocking the
loop. The file is written under a temporary name and moved into place when the
recorder closes.
"""

from __future__ import annotations

import os
import queue
import threading
from pathlib import Path

import cv2
import mujoco
import numpy as np

from kinrt_edge.core.errors import ConfigError
from kinrt_edge.data.video import VideoError, VideoWriter
from kinrt_edge.sim.render import CameraRenderer

_HEADER = 22  # pixels of caption above the camera views


class VideoRecorder:
    """One video for a whole run; scenes may change between episodes (each task has its own model)."""

    def __init__(self, path: str | os.PathLike, camera_names: tuple[str, ...], fps: float, size: int = 240, max_queue: int = 256):
        self.path = Path(path)
        if self.path.suffix.lower() != ".mp4":
            raise ConfigError(f"--record writes an .mp4 video, got {self.path.name!r}")
        if self.path.is_dir():
            raise ConfigError(f"--record {self.path}: this is a folder; give a video file name ending in .mp4")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(f"--record {self.path}: cannot create its folder ({err.strerror}); choose a path you can write to") from None
        self._tmp = self.path.with_name(f".{self.path.stem}.partial.mp4")
        self.camera_names, self.fps, self.size = tuple(camera_names), float(fps), int(size)
        # Opened here, not in the writer thread: a file that cannot be written is refused before the run, not after it.
        self._width, self._height = self.size * len(self.camera_names), self.size + _HEADER
        try:
            self._writer = VideoWriter(self._tmp, self.fps, self._width, self._height)
        except VideoError as err:
            self._tmp.unlink(missing_ok=True)
            raise ConfigError(f"--record {self.path}: {err}") from None
        self.frames = 0
        self.dropped = 0
        self._queue: queue.Queue = queue.Queue(maxsize=max_queue)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, name="kinrt-recorder", daemon=True)
        self._thread.start()

    def submit(self, model: mujoco.MjModel, data: mujoco.MjData, caption: str) -> None:
        """Queue the current scene (never blocks; drops the frame when the writer is behind)."""
        snapshot = (model, data.qpos.copy(), data.mocap_pos.copy(), data.mocap_quat.copy(), caption)
        try:
            self._queue.put_nowait(snapshot)
        except queue.Full:
            self.dropped += 1

    def _work(self) -> None:
        writer, width, height = self._writer, self._width, self._height
        renderer = model = data = None
        try:
            while (item := self._queue.get()) is not None:
                if item[0] is not model:  # a new scene: this thread's own data and renderer for it
                    if renderer is not None:
                        renderer.close()
                    model = item[0]
                    data = mujoco.MjData(model)
                    renderer = CameraRenderer(model, self.size, self.camera_names)
                data.qpos[:], data.mocap_pos[:], data.mocap_quat[:], caption = item[1:]
                mujoco.mj_kinematics(model, data)  # bodies and geoms ...
                mujoco.mj_comPos(model, data)
                mujoco.mj_camlight(model, data)  # ... and where the cameras and lights are now
                views = renderer.render(data)
                frame = np.zeros((height, width, 3), np.uint8)
                frame[_HEADER:] = np.concatenate([views[c] for c in self.camera_names], axis=1)  # (S, 3S, 3)
                cv2.putText(frame, caption, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
                writer.write(frame)
                self.frames += 1
        except BaseException as err:  # reported by close(), in the caller's thread
            self._error = err
            while self._queue.get() is not None:  # drain so that close() returns
                pass
        finally:
            if self._error is None:
                try:
                    writer.close()  # flushes the encoder and writes the index
                except BaseException as err:
                    self._error = err
            else:
                writer.abort()
            if renderer is not None:
                renderer.close()

    def close(self) -> Path:
        """Finish writing; the video is at ``path`` afterwards."""
        self._queue.put(None)
        self._thread.join()
        if self._error is not None:
            self._tmp.unlink(missing_ok=True)
            raise self._error
        try:
            os.replace(self._tmp, self.path)
        except OSError as err:  # keep the encoded video rather than lose it
            raise ConfigError(f"--record: cannot move the video to {self.path} ({err.strerror}); it is at {self._tmp}") from None
        return self.path
