"""Record scripted-expert demonstrations in the sim into a dataset folder (``kinrt-edge collect``).

Each control step records what the policy will see and what it must output:
the three camera views at the model's image size and the joint state, read
*before* the step, and the expert's absolute joint targets sent in that step.

Episode seeds for a task run ``seed, seed + 1, ...``; the same seed always
replays the same episode (scene poses and expert jitter both come from it).
Only successful episodes are kept unless ``keep_failed`` (then the flag is
recorded and the loader hides them by default); failed seeds are skipped and
the next seed tried, up to ``max_attempts`` per wanted episode. Collecting into
a folder that already holds a compatible dataset resumes: (task, seed) pairs
already stored are skipped and count toward ``episodes``.

``dataset_format="lerobot"`` writes a LeRobot v3.0 dataset instead (parquet + H.264 videos,
`kinrt_edge.data.lerobot_writer`): written whole into a hidden sibling and moved into place at the end, so
it never resumes and an interrupted collection leaves nothing.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from kinrt_edge.data.dataset import DatasetError, DatasetMeta, DemoWriter, Episode
from kinrt_edge.sim.env import DEFAULT_CONTROL_HZ, DIYRobotSim
from kinrt_edge.sim.expert import scripted_episode

BUDGET_HZ = 20.0  # Task.max_steps counts control steps at this rate
FORMATS = ("kinrt", "lerobot")


def record_episode(sim: DIYRobotSim, seed: int) -> Episode:
    """Reset ``sim`` with ``seed`` and record one scripted episode, cut at the task's step budget."""
    max_steps = round(sim.task.max_steps * sim.control_hz / BUDGET_HZ)
    images: dict[str, list[np.ndarray]] = {camera: [] for camera in sim.camera_names}
    states, actions = [], []
    for step, targets in enumerate(scripted_episode(sim, seed)):
        if step == max_steps:
            break
        states.append(sim.read_state())
        for camera, image in sim.read_images().items():
            images[camera].append(image)
        actions.append(targets)
        sim.send_targets(targets)
    return Episode(
        images={camera: np.stack(frames) for camera, frames in images.items()},  # (T, S, S, 3)
        state=np.asarray(states, dtype=np.float32),  # (T, 14)
        actions=np.asarray(actions, dtype=np.float32),  # (T, 14)
        task=sim.task.name,
        prompt=sim.task.prompt,
        seed=seed,
        success=bool(sim.succeeded),
    )


@dataclass
class TaskTally:
    kept: int = 0  # episodes in the dataset for this task (including ones already there)
    attempts: int = 0  # episodes simulated in this run
    successes: int = 0  # of those attempts


def collect(
    out: str | os.PathLike,
    tasks: Sequence[str],
    episodes: int,
    *,
    image_size: int = 64,
    seed: int = 0,
    control_hz: float = DEFAULT_CONTROL_HZ,
    keep_failed: bool = False,
    max_attempts: int = 3,
    on_episode: Callable[[str, Episode, TaskTally], None] | None = None,
    dataset_format: str = "kinrt",
) -> dict[str, TaskTally]:
    """Collect ``episodes`` successful demonstrations of each task into ``out``; returns a tally per task."""
    meta = DatasetMeta(control_hz=control_hz, image_size=image_size)
    if dataset_format == "lerobot":
        from kinrt_edge.data.lerobot_writer import LeRobotWriter  # pyarrow: only for this format

        writer = LeRobotWriter(out, meta)
        try:
            tallies = _collect(writer, {}, tasks, episodes, seed, control_hz, image_size, keep_failed, max_attempts, on_episode)
        except BaseException:
            writer.abort()
            raise
        writer.finish()
        return tallies
    if dataset_format != "kinrt":
        raise DatasetError(f"unknown dataset format {dataset_format!r}; choose one of {', '.join(FORMATS)}")
    writer = DemoWriter(out, meta)
    stored = {(e.task, e.seed): e.success for e in writer.episodes}
    return _collect(writer, stored, tasks, episodes, seed, control_hz, image_size, keep_failed, max_attempts, on_episode)


def _collect(writer, stored, tasks, episodes, seed, control_hz, image_size, keep_failed, max_attempts, on_episode) -> dict[str, TaskTally]:
    tallies = {}
    for task in tasks:
        tally = tallies[task] = TaskTally(kept=sum(ok for (t, _), ok in stored.items() if t == task))
        with DIYRobotSim(task, control_hz=control_hz, image_size=image_size) as sim:
            episode_seed = seed
            while tally.kept < episodes and tally.attempts < max_attempts * episodes:
                if (task, episode_seed) not in stored:
                    episode = record_episode(sim, episode_seed)
                    tally.attempts += 1
                    tally.successes += episode.success
                    if episode.success or keep_failed:
                        writer.add(episode)
                        tally.kept += episode.success
                    if on_episode is not None:
                        on_episode(task, episode, tally)
                episode_seed += 1
    return tallies
