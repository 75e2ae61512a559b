"""Record scripted-expert demonstrations in the sim into a dataset folder (``kinrt-edge collect``).

Each control step records what the policy will see and what it must output:
the three camera views at the model's image size and the joint state, read
*before* the step, and the expert's absolute joint targets sent in that step.

Episode seeds for a task run ``seed, seed + 1, ...``; the same seed always
replays the same episode (scene poses and expert jitter both come from it, and so do
the prompt it is recorded with, ``prompts="paraphrases"``: the task's paraphrases in
turn, `kinrt_edge.core.tasks.paraphrase_for`, and whether it starts where `run --robot`'s
approach leaves the arms, drawn with probability ``from_approach``: home, each joint off it
by up to the approach's settle tolerance, still; the expert's script starts from there).
Only successful episodes are kept unless ``keep_failed`` (then the flag is
recorded and the loader hides them by default); failed seeds are skipped and
the next seed tried, up to ``max_attempts`` per wanted episode. Collecting into
a folder that already holds a compatible dataset resumes: (task, seed) pairs
already stored are skipped and count toward ``episodes``.

``dataset_format="lerobot"`` writes a LeRobot v3.0 dataset instead (parquet + H.264 videos,
`kinrt_edge.data.lerobot_writer`): written whole into a hidden sibling and moved into place at the end, so
it never resumes and an interrupted collection leaves nothing.

``-o`` is checked before the first episode (`check_collect_output`): a folder of the format's own kind is
resumed (kinrt) or, with ``force``, replaced once the new dataset is complete; any other file or folder is
refused, ``force`` or not.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinrt_edge.core.outputs import check_output, replacing_folder
from kinrt_edge.core.start_tolerance import start_tolerance
from kinrt_edge.core.tasks import PROMPT_CHOICES, PROMPTS, paraphrase_for
from kinrt_edge.data.dataset import FORMAT_NAME, INDEX_FILE, DatasetError, DatasetMeta, DemoWriter, Episode
from kinrt_edge.sim.env import DEFAULT_CONTROL_HZ, DIYRobotSim
from kinrt_edge.sim.expert import scripted_episode

BUDGET_HZ = 20.0  # Task.max_steps counts control steps at this rate
FORMATS = ("kinrt", "lerobot")
SIM_ROBOT_TYPE = "diyrobot_sim"  # the robot_type of the LeRobot datasets collect writes: what --force may replace
KINDS = {"kinrt": "a kinrt-edge dataset folder", "lerobot": "a LeRobot dataset of sim demonstrations"}


def _json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def is_kinrt_dataset(path: Path) -> bool:
    return path.is_dir() and _json(path / INDEX_FILE).get("format") == FORMAT_NAME


def is_sim_lerobot_dataset(path: Path) -> bool:
    """A LeRobot dataset that collect recorded; one of a real robot (another robot_type) is never replaced."""
    info = _json(path / "meta" / "info.json")
    return path.is_dir() and "codebase_version" in info and info.get("robot_type") == SIM_ROBOT_TYPE


def check_collect_output(out: str | os.PathLike, dataset_format: str, force: bool) -> bool:
    """Refuse ``out`` unless absent, empty or of ``dataset_format``'s own kind; return whether it is to be replaced.
    A kinrt dataset without ``force`` is resumed (DemoWriter checks its settings), a LeRobot one is never resumed."""
    own = is_kinrt_dataset if dataset_format == "kinrt" else is_sim_lerobot_dataset
    resumable = dataset_format == "kinrt"
    ours = check_output(out, KINDS[dataset_format], own, force or resumable, command="kinrt-edge collect")
    return ours and force


@dataclass(frozen=True)
class Start:
    """How each episode begins, drawn from its seed: the prompt it is recorded with (``prompts``: "paraphrases", the
    task's in turn, or "canonical", PROMPTS) and whether it starts where `run --robot`'s approach leaves the arms
    (``from_approach``: the probability; it and the pose come from the seed's own stream, apart from the scene's and
    the expert's, so an episode from home is the one it was without this choice)."""

    prompts: str = "paraphrases"
    from_approach: float = 0.0

    def __post_init__(self):
        if self.prompts not in PROMPT_CHOICES:
            raise DatasetError(f"prompts must be one of {', '.join(PROMPT_CHOICES)}; got {self.prompts!r}")
        if not 0.0 <= self.from_approach <= 1.0:
            raise DatasetError(f"from_approach is a share of the episodes, 0 to 1; got {self.from_approach!r}")

    def prompt(self, task: str, seed: int) -> str:
        return paraphrase_for(task, seed) if self.prompts == "paraphrases" else PROMPTS[task]

    def pose(self, seed: int, home: np.ndarray) -> np.ndarray | None:
        """(14,) where the episode with ``seed`` starts; None: the sim's own, ``home`` exactly. An approach start is
        ``home`` (the start pose a bundle trained on these records) with each joint off it by up to its settle
        tolerance, drawn uniformly: anywhere the approach may hand the arms to the policy."""
        stream = np.random.default_rng([int(seed), 11])
        if not stream.random() < self.from_approach:
            return None
        tolerance = start_tolerance()
        return home + stream.uniform(-tolerance, tolerance)


def record_episode(sim: DIYRobotSim, seed: int, prompt: str | None = None, start_pose: np.ndarray | None = None) -> Episode:
    """Reset ``sim`` with ``seed`` (the arms still at ``start_pose``, default home) and record one scripted episode,
    cut at the task's step budget, with ``prompt`` (default: the task's own)."""
    max_steps = round(sim.task.max_steps * sim.control_hz / BUDGET_HZ)
    images: dict[str, list[np.ndarray]] = {camera: [] for camera in sim.camera_names}
    states, actions = [], []
    for step, targets in enumerate(scripted_episode(sim, seed, start_pose)):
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
        prompt=sim.task.prompt if prompt is None else prompt,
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
    replace: bool = False,
    prompts: str = "paraphrases",
    from_approach: float = 0.0,
) -> dict[str, TaskTally]:
    """Collect ``episodes`` successful demonstrations of each task into ``out``; returns a tally per task.
    ``replace`` (what `check_collect_output` said): write a new dataset that takes ``out``'s place only when done.
    ``prompts``, ``from_approach``: each episode's instruction and start (see the module's docstring)."""
    start = Start(prompts, from_approach)  # refused here, before the output folder is touched
    with replacing_folder(out, replace) as folder:
        return _collect_into(
            folder, tasks, episodes, image_size, seed, control_hz, keep_failed, max_attempts, on_episode, dataset_format, start
        )


def _collect_into(out, tasks, episodes, image_size, seed, control_hz, keep_failed, max_attempts, on_episode, dataset_format, start):
    meta = DatasetMeta(control_hz=control_hz, image_size=image_size)
    if dataset_format == "lerobot":
        from kinrt_edge.data.lerobot_writer import LeRobotWriter  # pyarrow: only for this format

        writer = LeRobotWriter(out, meta, robot_type=SIM_ROBOT_TYPE)
        try:
            tallies = _collect(writer, {}, tasks, episodes, seed, control_hz, image_size, keep_failed, max_attempts, on_episode, start)
        except BaseException:
            writer.abort()
            raise
        writer.finish()
        return tallies
    if dataset_format != "kinrt":
        raise DatasetError(f"unknown dataset format {dataset_format!r}; choose one of {', '.join(FORMATS)}")
    writer = DemoWriter(out, meta)
    stored = {(e.task, e.seed): e.success for e in writer.episodes}
    return _collect(writer, stored, tasks, episodes, seed, control_hz, image_size, keep_failed, max_attempts, on_episode, start)


def _collect(
    writer, stored, tasks, episodes, seed, control_hz, image_size, keep_failed, max_attempts, on_episode, start
) -> dict[str, TaskTally]:
    tallies = {}
    for task in tasks:
        tally = tallies[task] = TaskTally(kept=sum(ok for (t, _), ok in stored.items() if t == task))
        with DIYRobotSim(task, control_hz=control_hz, image_size=image_size) as sim:
            episode_seed = seed
            while tally.kept < episodes and tally.attempts < max_attempts * episodes:
                if (task, episode_seed) not in stored:
                    episode = record_episode(sim, episode_seed, start.prompt(task, episode_seed), start.pose(episode_seed, sim.robot.home))
                    tally.attempts += 1
                    tally.successes += episode.success
                    if episode.success or keep_failed:
                        writer.add(episode)
                        tally.kept += episode.success
                    if on_episode is not None:
                        on_episode(task, episode, tally)
                episode_seed += 1
    return tallies
