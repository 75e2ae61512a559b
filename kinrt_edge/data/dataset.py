"""Demonstration datasets on disk: the format, a writer and a loader (numpy only).

One folder per dataset::

    data/
      dataset.json            format version, control rate, image size, cameras,
                              joint names and the episode index (below)
      episode_000000.npz      one compressed archive per episode
      episode_000001.npz
      ...

Each ``episode_NNNNNN.npz`` holds, for an episode of T frames recorded at the
control rate:

    images/<camera>   uint8   (T, S, S, 3)  RGB at the model's resolution S,
                                            rendered once at collection time so
                                            training never re-renders
    state             float32 (T, 14)       measured joint positions at frame t
    actions           float32 (T, 14)       absolute joint targets commanded
                                            after observing frame t
    task, prompt      str     ()            task name and language instruction
    seed              int64   ()            seed that generated the episode
    success           bool    ()            whether the episode solved its task

Vectors follow ``kinrt_edge.core.joints.JOINT_NAMES``. ``dataset.json`` repeats the
per-episode metadata (plus ``num_frames``) so a dataset can be indexed without
opening any archive. Every file is written atomically (temp file in the same
folder, then ``os.replace``), and the index is rewritten after each episode,
so an interrupted collection leaves a valid, shorter dataset.

Action chunks: the policy predicts ``horizon`` (50) future actions per frame,
``chunk[t] = actions[t : t + horizon]``. Past the episode's end the chunk is
padded by repeating the last action (the robot holds its final target), as
LeRobot's clamped ``delta_timestamps`` and openpi do; ``is_pad`` marks those
steps.
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinrt_edge.core.errors import KinRTError
from kinrt_edge.core.fsio import atomic_write
from kinrt_edge.core.joints import CAMERA_NAMES, JOINT_NAMES, NUM_JOINTS

FORMAT_NAME = "kinrt-edge-demonstrations"
FORMAT_VERSION = 1
INDEX_FILE = "dataset.json"
ACTION_HORIZON = 50  # the paper's H


class DatasetError(KinRTError):
    """A dataset folder, episode or labels file is missing, malformed or inconsistent."""


@dataclass(frozen=True)
class DatasetMeta:
    control_hz: float
    image_size: int
    cameras: tuple[str, ...] = CAMERA_NAMES
    joint_names: tuple[str, ...] = JOINT_NAMES
    format_version: int = FORMAT_VERSION


@dataclass(frozen=True)
class Episode:
    images: dict[str, np.ndarray]  # camera -> (T, S, S, 3) uint8; empty when loaded without images
    state: np.ndarray  # (T, 14) float32
    actions: np.ndarray  # (T, 14) float32
    task: str
    prompt: str
    seed: int
    success: bool

    @property
    def num_frames(self) -> int:
        return len(self.actions)


@dataclass(frozen=True)
class EpisodeInfo:
    index: int  # position in dataset.json (stable even when failures are filtered out)
    file: str
    task: str
    prompt: str
    seed: int
    success: bool
    num_frames: int


@dataclass(frozen=True)
class DemoFrame:
    images: dict[str, np.ndarray]  # camera -> (S, S, 3) uint8
    state: np.ndarray  # (14,)
    action_chunk: np.ndarray  # (H, 14)
    action_is_pad: np.ndarray  # (H,) bool, True past the episode end
    task: str
    prompt: str
    episode_index: int
    frame_index: int


def action_chunks(actions: np.ndarray, horizon: int = ACTION_HORIZON) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame chunks of the next ``horizon`` actions, padded with the last action.

    actions (T, D) -> chunks (T, H, D), is_pad (T, H).
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    num_frames = len(actions)
    steps = np.arange(num_frames)[:, None] + np.arange(horizon)[None, :]  # (T, H)
    is_pad = steps >= num_frames
    return actions[np.minimum(steps, num_frames - 1)], is_pad


class DemoWriter:
    """Appends episodes to a dataset folder, creating it or continuing a compatible one."""

    def __init__(self, root: str | os.PathLike, meta: DatasetMeta):
        self.root = Path(root)
        self.meta = meta
        index_path = self.root / INDEX_FILE
        if index_path.exists():
            existing, self._episodes = _read_index(self.root)
            if existing != meta:
                raise DatasetError(
                    f"{self.root} already holds a dataset recorded with {existing}, which differs from "
                    f"{meta}; write to a new folder or collect with the same settings"
                )
        else:
            if self.root.exists() and any(self.root.iterdir()):
                raise DatasetError(f"{self.root} is not empty and has no {INDEX_FILE}; choose an empty or new folder")
            self.root.mkdir(parents=True, exist_ok=True)
            self._episodes = []
            self._write_index()

    @property
    def episodes(self) -> tuple[EpisodeInfo, ...]:
        """Every episode in the index so far, failures included."""
        return tuple(self._episodes)

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    def add(self, episode: Episode) -> EpisodeInfo:
        """Validate and write one episode, then rewrite the index."""
        check_episode(episode, self.meta)
        info = EpisodeInfo(
            index=len(self._episodes),
            file=f"episode_{len(self._episodes):06d}.npz",
            task=episode.task,
            prompt=episode.prompt,
            seed=int(episode.seed),
            success=bool(episode.success),
            num_frames=episode.num_frames,
        )
        arrays = {f"images/{camera}": episode.images[camera] for camera in self.meta.cameras}
        arrays.update(
            state=episode.state.astype(np.float32),
            actions=episode.actions.astype(np.float32),
            task=np.array(info.task),
            prompt=np.array(info.prompt),
            seed=np.array(info.seed, dtype=np.int64),
            success=np.array(info.success),
        )
        atomic_write(self.root / info.file, lambda f: np.savez_compressed(f, **arrays))
        self._episodes.append(info)
        self._write_index()
        return info

    def _write_index(self) -> None:
        index = {
            "format": FORMAT_NAME,
            "format_version": self.meta.format_version,
            "control_hz": self.meta.control_hz,
            "image_size": self.meta.image_size,
            "cameras": list(self.meta.cameras),
            "joint_names": list(self.meta.joint_names),
            "episodes": [{k: getattr(e, k) for k in ("file", "task", "prompt", "seed", "success", "num_frames")} for e in self._episodes],
        }
        text = json.dumps(index, indent=1) + "\n"
        atomic_write(self.root / INDEX_FILE, text)


class DemoDataset:
    """Read-only view of a dataset folder with per-frame access and action chunks.

    ``include_failed=False`` hides episodes recorded with ``success=False``;
    frame indices run over the episodes shown, in index order.
    """

    # The dataset's own normalization statistics (name -> NormStats-like dict in the policy's joint order and units),
    # when its format carries them (LeRobot's meta/stats.json); this format has none: they are computed from the data.
    stats: dict[str, dict[str, np.ndarray]] | None = None
    # where each of those came from, for errors: {"state": "<file>: <key>", "action": ...}
    stats_source: dict[str, str] | None = None

    def __init__(self, root: str | os.PathLike, *, include_failed: bool = False, cache_episodes: int = 8):
        self.root = Path(root)
        meta, episodes = _read_index(self.root)
        self._show(meta, episodes, include_failed, cache_episodes)

    def _show(self, meta: DatasetMeta, episodes: list[EpisodeInfo], include_failed: bool, cache_episodes: int) -> None:
        """Index the episodes shown (shared with the other formats' readers, which subclass this view)."""
        self.meta = meta
        self.episodes: tuple[EpisodeInfo, ...] = tuple(e for e in episodes if include_failed or e.success)
        if not self.episodes:
            raise DatasetError(f"{self.root} has no {'' if include_failed else 'successful '}episodes")
        lengths = np.array([e.num_frames for e in self.episodes])
        self._first_frame = np.concatenate([[0], np.cumsum(lengths)])  # (E + 1,)
        self._cache: OrderedDict[int, Episode] = OrderedDict()
        self._cache_size = cache_episodes

    def __len__(self) -> int:
        return int(self._first_frame[-1])

    @property
    def num_frames(self) -> int:
        return len(self)

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(sorted({e.task for e in self.episodes}))

    def load_episode(self, position: int, *, images: bool = True) -> Episode:
        """Episode at ``position`` in ``self.episodes``; ``images=False`` skips decompressing frames."""
        if images and position in self._cache:
            self._cache.move_to_end(position)
            return self._cache[position]
        episode = self._read(self.episodes[position], images)
        if images and self._cache_size > 0:
            self._cache[position] = episode
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        return episode

    def _read(self, info: EpisodeInfo, images: bool) -> Episode:
        return _read_episode(self.root / info.file, info, self.meta, images)

    def iter_episodes(self, *, images: bool = True) -> Iterator[tuple[EpisodeInfo, Episode]]:
        for position, info in enumerate(self.episodes):
            yield info, self.load_episode(position, images=images)

    def locate(self, frame: int) -> tuple[int, int]:
        """Global frame number -> (position in ``self.episodes``, frame within that episode)."""
        if not 0 <= frame < len(self):
            raise IndexError(f"frame {frame} out of range for a dataset of {len(self)} frames")
        position = int(np.searchsorted(self._first_frame, frame, side="right")) - 1
        return position, frame - int(self._first_frame[position])

    def frame(self, frame: int, horizon: int = ACTION_HORIZON) -> DemoFrame:
        position, t = self.locate(frame)
        episode = self.load_episode(position)
        steps = np.minimum(np.arange(t, t + horizon), episode.num_frames - 1)  # (H,)
        return DemoFrame(
            images={camera: episode.images[camera][t] for camera in self.meta.cameras},
            state=episode.state[t],
            action_chunk=episode.actions[steps],
            action_is_pad=np.arange(t, t + horizon) >= episode.num_frames,
            task=episode.task,
            prompt=episode.prompt,
            episode_index=self.episodes[position].index,
            frame_index=t,
        )

    def frame_table(self) -> dict[str, np.ndarray]:
        """Per global frame: dataset episode index, frame within episode, task id (into ``self.tasks``)."""
        task_id = {task: i for i, task in enumerate(self.tasks)}
        lengths = [e.num_frames for e in self.episodes]
        return {
            "episode_index": np.repeat([e.index for e in self.episodes], lengths).astype(np.int64),
            "frame_index": np.concatenate([np.arange(n) for n in lengths]).astype(np.int64),
            "task_index": np.repeat([task_id[e.task] for e in self.episodes], lengths).astype(np.int64),
        }

    def all_action_chunks(self, horizon: int = ACTION_HORIZON) -> np.ndarray:
        """Action chunks of every frame, (N, H, 14) float32, without touching the images."""
        chunks = [action_chunks(ep.actions, horizon)[0] for _, ep in self.iter_episodes(images=False)]
        return np.concatenate(chunks).astype(np.float32)


def _read_index(root: Path) -> tuple[DatasetMeta, list[EpisodeInfo]]:
    index_path = root / INDEX_FILE
    if not root.is_dir():
        raise DatasetError(f"dataset folder {root} does not exist; record one with `kinrt-edge collect`")
    if not index_path.is_file():
        raise DatasetError(f"{root} is not a kinrt-edge dataset: {INDEX_FILE} is missing (record one with `kinrt-edge collect`)")
    try:
        index = json.loads(index_path.read_text())
        if index.get("format") != FORMAT_NAME:
            raise DatasetError(f"{index_path} is not a {FORMAT_NAME} index (format={index.get('format')!r})")
        if index["format_version"] != FORMAT_VERSION:
            raise DatasetError(
                f"{index_path} has format version {index['format_version']}, this kinrt-edge reads "
                f"version {FORMAT_VERSION}; re-collect the dataset or use a matching kinrt-edge"
            )
        meta = DatasetMeta(
            control_hz=float(index["control_hz"]),
            image_size=int(index["image_size"]),
            cameras=tuple(index["cameras"]),
            joint_names=tuple(index["joint_names"]),
            format_version=int(index["format_version"]),
        )
        episodes = [
            EpisodeInfo(
                index=i,
                file=str(e["file"]),
                task=str(e["task"]),
                prompt=str(e["prompt"]),
                seed=int(e["seed"]),
                success=bool(e["success"]),
                num_frames=int(e["num_frames"]),
            )
            for i, e in enumerate(index["episodes"])
        ]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise DatasetError(f"{index_path} is malformed ({type(err).__name__}: {err})") from None
    if meta.joint_names != JOINT_NAMES:
        raise DatasetError(f"{index_path} was recorded with joints {list(meta.joint_names)}, expected {list(JOINT_NAMES)}")
    return meta, episodes


def _read_episode(path: Path, info: EpisodeInfo, meta: DatasetMeta, images: bool) -> Episode:
    if not path.is_file():
        raise DatasetError(f"episode file {path} listed in {INDEX_FILE} is missing")
    try:
        with np.load(path, allow_pickle=False) as archive:
            episode = Episode(
                images={c: archive[f"images/{c}"] for c in meta.cameras} if images else {},
                state=archive["state"],
                actions=archive["actions"],
                task=str(archive["task"]),
                prompt=str(archive["prompt"]),
                seed=int(archive["seed"]),
                success=bool(archive["success"]),
            )
    except (OSError, KeyError, ValueError) as err:
        raise DatasetError(f"episode file {path} is unreadable or incomplete ({err})") from None
    if episode.num_frames != info.num_frames or episode.task != info.task:
        raise DatasetError(
            f"{path} holds {episode.num_frames} frames of {episode.task!r}, but {INDEX_FILE} lists "
            f"{info.num_frames} frames of {info.task!r}; the dataset was modified, re-collect it"
        )
    check_episode(episode, meta, check_images=images)
    return episode


def check_episode(episode: Episode, meta: DatasetMeta, *, check_images: bool = True) -> None:
    n = episode.num_frames
    if n < 1:
        raise DatasetError("an episode needs at least one frame")
    for name in ("state", "actions"):
        array = getattr(episode, name)
        if array.shape != (n, NUM_JOINTS):
            raise DatasetError(f"episode {name} has shape {array.shape}, expected ({n}, {NUM_JOINTS})")
        if not np.all(np.isfinite(array)):
            raise DatasetError(f"episode {name} contains NaN or inf values")
    if not check_images:
        return
    if set(episode.images) != set(meta.cameras):
        raise DatasetError(f"episode cameras {sorted(episode.images)} differ from the dataset's {list(meta.cameras)}")
    size = meta.image_size
    for camera, frames in episode.images.items():
        if frames.dtype != np.uint8 or frames.shape != (n, size, size, 3):
            raise DatasetError(f"camera {camera} frames are {frames.dtype} {frames.shape}, expected uint8 ({n}, {size}, {size}, 3)")
