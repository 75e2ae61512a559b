"""Observations drawn from a recorded demonstration set: what the robot's cameras actually show, for the fidelity gate.

The seeded synthetic observations (`observations.py`) are smooth noise: on them a trained router has no preference
(the shipped bundle's top-two margins: min 0.02, p5 0.10, against min 0.38, p5 0.96 on 64 held-out demonstration
frames), so a gate run only on them counts router flips no robot would see and misses errors real scenes provoke.
"""

from __future__ import annotations

import os

import numpy as np

from kinrt_edge.bench.observations import Observation
from kinrt_edge.core import tasks
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.data.dataset import DemoFrame
from kinrt_edge.data.dataset_sources import open_dataset


def dataset_frames(root: str | os.PathLike, manifest, count: int, seed: int = 0) -> list[tuple[Observation, DemoFrame]]:
    """``count`` frames of the demonstration set at ``root``, spread at random over its episodes (``seed``), each as an
    observation with the prompt the bundle was trained with for its task (its manifest's ``task_prompts``; the
    frame's own prompt for tasks outside the sim's) and its own flow-matching noise seed, beside the recorded frame
    (its action chunk: what the demonstrator did next)."""
    dataset = open_dataset(root, image_size=manifest.image_size)
    if len(dataset) < count:
        raise ConfigError(f"{root} holds {len(dataset)} frames, {count} are wanted; record more episodes or ask for fewer frames")
    rng = np.random.default_rng(seed)
    frames = []
    for index in np.sort(rng.choice(len(dataset), size=count, replace=False)):
        frame = dataset.frame(int(index), horizon=manifest.horizon)
        prompt = tasks.recorded_prompt(frame.task, frame.prompt, manifest.task_prompts)
        obs = Observation(dict(frame.images), prompt, frame.state.astype(np.float32), seed=int(rng.integers(1 << 31)))
        frames.append((obs, frame))
    return frames


def dataset_observations(root: str | os.PathLike, manifest, count: int, seed: int = 0) -> list[Observation]:
    """The observations of ``dataset_frames`` (the fidelity gate's frames)."""
    return [obs for obs, _ in dataset_frames(root, manifest, count, seed)]
