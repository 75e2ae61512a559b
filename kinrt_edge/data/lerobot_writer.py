"""Demonstrations written as a LeRobot v3.0 dataset (``collect --format lerobot``): parquet + H.264 mp4.

The whole dataset is one chunk: ``data/chunk-000/file-000.parquet`` with every frame, one video per camera
(``videos/observation.images.<camera>/chunk-000/file-000.mp4``, the episodes one after the other, each
episode's ``from_timestamp``/``to_timestamp`` in ``meta/episodes``), ``meta/tasks.parquet`` (the prompts),
``meta/stats.json`` and ``meta/info.json``. Vectors are radians in the policy's joint order (the state feature
records ``"unit": "rad"``, which our reader's ``--units auto`` follows). Besides LeRobot's columns the episode
table carries ``kinrt/task``, ``kinrt/seed`` and ``kinrt/success``.

Everything is written into a hidden sibling folder and renamed into place by `finish()`, so a run that fails
or is interrupted leaves no half-written dataset (and `abort()` removes the sibling).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from kinrt_edge.core.fsio import atomic_write
from kinrt_edge.core.joints import JOINT_NAMES, NUM_JOINTS
from kinrt_edge.data import lerobot_format as fmt
from kinrt_edge.data.dataset import DatasetError, DatasetMeta, Episode, check_episode
from kinrt_edge.data.video import VideoWriter, video_info

CAMERA_KEY = "observation.images.{camera}"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # the ones LeRobot's stats carry (q01 ... q99)


def _vector_stats(x: np.ndarray) -> dict:
    x = np.asarray(x, np.float64)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    out.update({f"q{round(q * 100):02d}": np.quantile(x, q, axis=0) for q in QUANTILES})
    return out


class _PixelStats:
    """Per-channel pixel statistics in [0, 1] over every frame (LeRobot's image stats have shape (3, 1, 1))."""

    def __init__(self):
        self.n, self.sum, self.sq = 0, np.zeros(3), np.zeros(3)
        self.min, self.max = np.full(3, np.inf), np.full(3, -np.inf)

    def add(self, frames: np.ndarray) -> None:
        x = frames.reshape(-1, 3).astype(np.float64) / 255.0
        self.n += len(x)
        self.sum += x.sum(0)
        self.sq += (x**2).sum(0)
        self.min, self.max = np.minimum(self.min, x.min(0)), np.maximum(self.max, x.max(0))

    def result(self, frames: int) -> dict:
        mean = self.sum / self.n
        shape = lambda v: np.asarray(v).reshape(3, 1, 1)
        return {
            "min": shape(self.min),
            "max": shape(self.max),
            "mean": shape(mean),
            "std": shape(np.sqrt(np.maximum(self.sq / self.n - mean**2, 0.0))),
            "count": np.array([frames]),
        }


def _tolist(stats: dict) -> dict:
    return {key: {k: np.asarray(v).tolist() for k, v in entry.items()} for key, entry in stats.items()}


class LeRobotWriter:
    """Episodes in, a LeRobot v3.0 dataset out at ``root`` once `finish()` runs."""

    def __init__(self, root: str | os.PathLike, meta: DatasetMeta, *, robot_type: str = "diyrobot_sim", crf: int = 18):
        self.root = Path(os.path.abspath(root))
        if self.root.exists() and (not self.root.is_dir() or any(self.root.iterdir())):
            raise DatasetError(f"{self.root} exists and is not an empty folder; a LeRobot dataset is written whole: choose a new folder")
        fps = round(meta.control_hz)
        if abs(fps - meta.control_hz) > 1e-9:
            raise DatasetError(f"LeRobot datasets have an integer fps; the control rate {meta.control_hz} Hz is not one")
        self.meta, self.fps, self.robot_type, self.crf = meta, fps, robot_type, crf
        self.root.parent.mkdir(parents=True, exist_ok=True)
        self._stage = Path(tempfile.mkdtemp(dir=self.root.parent, prefix=f".{self.root.name}.lerobot-"))
        self._videos: dict[str, VideoWriter] = {}
        self._pixels = {camera: _PixelStats() for camera in meta.cameras}
        self._frames: list[dict[str, np.ndarray]] = []  # per episode: state, action, episode and frame indices, task index
        self._episodes: list[dict] = []
        self._tasks: dict[str, int] = {}
        self._total = 0

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    def _video(self, camera: str) -> VideoWriter:
        if camera not in self._videos:
            path = self._stage / fmt.VIDEO_PATH.format(video_key=CAMERA_KEY.format(camera=camera), chunk_index=0, file_index=0)
            path.parent.mkdir(parents=True, exist_ok=True)
            size = self.meta.image_size
            self._videos[camera] = VideoWriter(path, self.fps, size, size, crf=self.crf, gop=self.fps)  # a key frame a second: cheap seeks
        return self._videos[camera]

    def add(self, episode: Episode) -> None:
        check_episode(episode, self.meta)
        index, n = len(self._episodes), episode.num_frames
        task_index = self._tasks.setdefault(episode.prompt, len(self._tasks))
        row = {
            "episode_index": index,
            "tasks": [episode.prompt],
            "length": n,
            "data/chunk_index": 0,
            "data/file_index": 0,
            "dataset_from_index": self._total,
            "dataset_to_index": self._total + n,
        }
        for camera in self.meta.cameras:
            video = self._video(camera)
            start = video.frames
            for frame in episode.images[camera]:
                video.write(frame)
            self._pixels[camera].add(episode.images[camera])
            key = CAMERA_KEY.format(camera=camera)
            row.update(
                {
                    f"videos/{key}/chunk_index": 0,
                    f"videos/{key}/file_index": 0,
                    f"videos/{key}/from_timestamp": start / self.fps,  # frame i of the file is at i / fps
                    f"videos/{key}/to_timestamp": (start + n) / self.fps,
                }
            )
        row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        row.update({"kinrt/task": episode.task, "kinrt/seed": int(episode.seed), "kinrt/success": bool(episode.success)})
        self._episodes.append(row)
        self._frames.append(
            {
                "state": episode.state.astype(np.float32),
                "action": episode.actions.astype(np.float32),
                "episode_index": np.full(n, index, np.int64),
                "frame_index": np.arange(n, dtype=np.int64),
                "task_index": np.full(n, task_index, np.int64),
            }
        )
        self._total += n

    def finish(self) -> Path:
        """Write the tables and metadata, close the videos and move the dataset into place."""
        if not self._episodes:
            self.abort()
            raise DatasetError(f"no episodes to write to {self.root}")
        try:
            for video in self._videos.values():
                video.close()
            self._write_data()
            self._write_meta()
            if self.root.exists():  # an empty folder (checked at the start) makes way for the finished dataset
                self.root.rmdir()
            os.replace(self._stage, self.root)
        except BaseException:
            self.abort()
            raise
        return self.root

    def abort(self) -> None:
        for video in self._videos.values():
            video.abort()
        shutil.rmtree(self._stage, ignore_errors=True)

    def _write_data(self) -> None:
        cat = {k: np.concatenate([f[k] for f in self._frames]) for k in self._frames[0]}
        n = len(cat["state"])
        vectors = lambda x: pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1), pa.float32()), NUM_JOINTS)
        table = pa.table(
            {
                "observation.state": vectors(cat["state"]),
                "action": vectors(cat["action"]),
                "timestamp": pa.array((cat["frame_index"] / self.fps).astype(np.float32)),
                "frame_index": pa.array(cat["frame_index"]),
                "episode_index": pa.array(cat["episode_index"]),
                "index": pa.array(np.arange(n, dtype=np.int64)),
                "task_index": pa.array(cat["task_index"]),
            }
        )
        self._parquet(fmt.DATA_PATH.format(chunk_index=0, file_index=0), table)
        self._stats = {"observation.state": _vector_stats(cat["state"]), "action": _vector_stats(cat["action"])}

    def _write_meta(self) -> None:
        self._parquet(fmt.EPISODES_PATH.format(chunk_index=0, file_index=0), pa.Table.from_pylist(self._episodes))
        tasks = sorted(self._tasks.items(), key=lambda kv: kv[1])
        table = pa.table({"task_index": pa.array([i for _, i in tasks], pa.int64()), "__index_level_0__": pa.array([t for t, _ in tasks])})
        # pandas metadata: LeRobot reads tasks.parquet with pandas and looks tasks up by the index (the instruction)
        pandas_meta = {
            "index_columns": ["__index_level_0__"],
            "column_indexes": [],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
                {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
            ],
        }
        self._parquet(fmt.TASKS_PATH, table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}))
        stats = dict(self._stats)
        features = {
            "observation.state": {"dtype": "float32", "shape": [NUM_JOINTS], "names": list(JOINT_NAMES), "unit": "rad"},
            "action": {"dtype": "float32", "shape": [NUM_JOINTS], "names": list(JOINT_NAMES), "unit": "rad"},
        }
        size = self.meta.image_size
        for camera in self.meta.cameras:
            key = CAMERA_KEY.format(camera=camera)
            info = video_info(self._stage / fmt.VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0))
            features[key] = {
                "dtype": "video",
                "shape": [size, size, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": info.height,
                    "video.width": info.width,
                    "video.codec": info.codec,
                    "video.pix_fmt": info.pix_fmt,
                    "video.is_depth_map": False,
                    "video.fps": self.fps,
                    "video.channels": 3,
                    "has_audio": False,
                },
            }
            stats[key] = self._pixels[camera].result(self._total)
        features.update(fmt.INDEX_FEATURES)
        atomic_write(self._stage / fmt.STATS_PATH, json.dumps(_tolist(stats), indent=1))
        info = {
            "codebase_version": "v3.0",
            "robot_type": self.robot_type,
            "total_episodes": len(self._episodes),
            "total_frames": self._total,
            "total_tasks": len(self._tasks),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": self.fps,
            "splits": {"train": f"0:{len(self._episodes)}"},
            "data_path": fmt.DATA_PATH,
            "video_path": fmt.VIDEO_PATH,
            "features": features,
        }
        atomic_write(self._stage / fmt.INFO_PATH, json.dumps(info, indent=4))

    def _parquet(self, relative: str, table: pa.Table) -> None:
        path = self._stage / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path, compression="snappy")
