"""Open a demonstrations folder in whichever format it is: this project's (`dataset.json` + `.npz`) or LeRobot's
(`meta/info.json`, v2.1 or v3.0; `kinrt_edge.data.lerobot_reader`). `cluster` and `train` read through here."""

from __future__ import annotations

import os
from pathlib import Path

from kinrt_edge.data.dataset import DemoDataset
from kinrt_edge.data.lerobot_format import LeRobotKeys, is_lerobot


def open_dataset(
    root: str | os.PathLike, *, keys: LeRobotKeys | None = None, image_size: int | None = None, include_failed: bool = False
) -> DemoDataset:
    """The dataset at ``root``; ``keys`` and ``image_size`` (frames resized with pad to it) apply to LeRobot datasets."""
    root = Path(root)
    if is_lerobot(root):
        from kinrt_edge.data.lerobot_reader import LeRobotDemoDataset  # pyarrow: only where a LeRobot dataset is read

        return LeRobotDemoDataset(root, keys=keys, image_size=image_size, include_failed=include_failed)
    return DemoDataset(root, include_failed=include_failed)
