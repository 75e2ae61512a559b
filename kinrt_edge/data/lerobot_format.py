"""The LeRobot dataset layout (v2.1 and v3.0) and how its keys map onto the policy's cameras, state and actions.

Both versions keep ``meta/info.json`` (``codebase_version``, ``fps``, ``features`` {key: {dtype, shape, names}},
``data_path``, ``video_path``, ``chunks_size``):

* v2.1: one parquet and one mp4 per camera per episode (``data/chunk-000/episode_000000.parquet``,
  ``videos/chunk-000/<camera key>/episode_000000.mp4``), ``meta/episodes.jsonl``, ``meta/tasks.jsonl`` and
  ``meta/episodes_stats.jsonl``;
* v3.0: many episodes per parquet (``data/chunk-000/file-000.parquet``) and per mp4, concatenated
  (``videos/<camera key>/chunk-000/file-000.mp4``); ``meta/episodes/chunk-000/file-000.parquet`` says where each
  episode lies (``dataset_from_index``/``dataset_to_index`` rows, ``videos/<key>/from_timestamp``/``to_timestamp``),
  ``meta/tasks.parquet`` holds the instructions and ``meta/stats.json`` the dataset's statistics.

Frames carry ``observation.state``, ``action``, ``timestamp``, ``frame_index``, ``episode_index``, ``index`` and
``task_index`` columns. Key mapping (`LeRobotKeys`): each dataset camera whose last name part is a policy camera
or one of the DIYRobot's (``observation.images.cam_high`` -> ``base_0_rgb``, `kinrt_edge.core.joints.CAMERA_ALIASES`)
maps by itself; state and action are ``observation.state`` and ``action``; vectors are taken in the policy's joint
order. Units: ``auto`` reads the ``unit`` this project's writer records on the state feature, else degrees (the
DIYRobot's recorder writes absolute degrees); ``deg`` and ``rad`` force it.
"""

from __future__ import annotations

import json
import string
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_bridge.motor_table import MotorTable
from kinrt_edge.core import json_fields as fields
from kinrt_edge.core.contained_path import contained_path
from kinrt_edge.core.joints import CAMERA_ALIASES, CAMERA_NAMES, JOINT_NAMES, NUM_JOINTS
from kinrt_edge.core.units import UnitConversion
from kinrt_edge.data.dataset import DatasetError

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V21_EPISODES, V21_TASKS, V21_EPISODES_STATS = "meta/episodes.jsonl", "meta/tasks.jsonl", "meta/episodes_stats.jsonl"
VERSIONS = ("v2.1", "v3.0")
# info.json's path templates and the fields each may use, by version (v3.0's data files: DATA_PATH, as LeRobot writes)
TEMPLATES = {
    "v2.1": {"data_path": ("episode_chunk", "episode_index"), "video_path": ("episode_chunk", "video_key", "episode_index")},
    "v3.0": {"video_path": ("video_key", "chunk_index", "file_index")},
}
UNITS = ("auto", "deg", "rad")
IMAGE_DTYPES = ("video", "image")
# Columns every LeRobot frame carries besides the features (LeRobot's DEFAULT_FEATURES).
INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


@dataclass(frozen=True)
class LeRobotKeys:
    """Which dataset keys feed the policy: cameras (dataset key -> policy camera; empty: by name), state, action, units."""

    cameras: dict[str, str] = field(default_factory=dict)
    state: str = "observation.state"
    action: str = "action"
    units: str = "auto"


@dataclass(frozen=True)
class ResolvedKeys:
    cameras: dict[str, str]  # policy camera -> dataset key
    state: str
    action: str
    units: str  # what the dataset's vectors were read as: deg or rad
    # dataset units <-> the robot's (kinrt_edge/core/units.py): degrees, each gripper's motor angle through the
    # shipped motor table's gripper scale (the DIYRobot's recorder writes the gripper motor's angle, not travel)
    conversion: UnitConversion

    def to_robot(self, x: np.ndarray) -> np.ndarray:
        return self.conversion.to_robot(x)


def parse_camera_map(specs: list[str] | None) -> dict[str, str]:
    """``DATASET_KEY=CAMERA`` options -> {dataset key: policy camera}, the camera a policy name or a DIYRobot alias."""
    out: dict[str, str] = {}
    for spec in specs or []:
        key, sep, camera = spec.partition("=")
        camera = CAMERA_ALIASES.get(camera.strip(), camera.strip())
        if not sep or not key.strip() or camera not in CAMERA_NAMES:
            raise DatasetError(
                f"--lerobot-camera {spec!r}: give DATASET_KEY=CAMERA with CAMERA one of {', '.join(CAMERA_NAMES)} "
                f"(or {', '.join(CAMERA_ALIASES)}), e.g. observation.images.cam_high=base_0_rgb"
            )
        out[key.strip()] = camera
    return out


def is_lerobot(root: Path) -> bool:
    return (root / INFO_PATH).is_file()


def read_info(root: Path) -> dict:
    """``meta/info.json``, each field this reader uses typed (one DatasetError naming the file, field, value and
    what is expected); the path templates checked by a dry run, so a bad one is refused before any episode is read."""
    path = root / INFO_PATH
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise DatasetError(f"{path} is not a LeRobot info.json ({type(err).__name__}: {err})") from None
    check = dict(source=path, error=DatasetError)
    fields.mapping(info, field="the whole file", **check)
    for name in ("codebase_version", "features", "fps"):
        if name not in info:
            raise DatasetError(f"{path} is not a LeRobot info.json (it has no {name})")
    version = fields.text(info["codebase_version"], field="codebase_version", **check)
    if version not in VERSIONS:
        raise DatasetError(
            f"{root} is a LeRobot {version} dataset; this reader takes {' and '.join(VERSIONS)} "
            "(convert it with LeRobot's converter to v3.0)"
        )
    fields.number(info["fps"], field="fps", **check)
    fields.integer(info.get("chunks_size", 1000), field="chunks_size", **check)
    for key, feature in fields.mapping(info["features"], field="features", **check).items():
        fields.mapping(feature, field=f"features.{key}", **check)
        fields.text(feature.get("dtype"), field=f"features.{key}.dtype", **check)
        shape = feature.get("shape", [])
        if not isinstance(shape, list) or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in shape):
            raise DatasetError(f"{path}: features.{key}.shape is {str(shape)[:80]!r}; expected a list of integers >= 1")
    if version == "v2.1" and "data_path" not in info:
        raise DatasetError(f"{path} is not a LeRobot v2.1 info.json (it has no data_path)")
    for name in TEMPLATES[version]:
        if name in info or name == "video_path" and version == "v3.0":
            dry_run = {k: "observation.images.cam" if k == "video_key" else 0 for k in TEMPLATES[version][name]}
            template_path(root, info, name, **dry_run)
    return info


def template_path(root: Path, info: dict, name: str, **values) -> Path:
    """The file ``info.json``'s template ``name`` (data_path, video_path) gives for ``values``, inside ``root``.
    Only plain fields of ``values`` may appear (no ``{0}``, no attribute or index access); the path must stay in the
    dataset folder, no symlink leading out."""
    source = root / INFO_PATH
    template = info.get(name, VIDEO_PATH if name == "video_path" else None)  # v3.0 may leave LeRobot's default implied
    expected = f"a path template with fields among {{{'}, {'.join(values)}}}"
    if not isinstance(template, str):
        raise DatasetError(f"{source}: {name} is {str(template)[:80]!r}; expected {expected}")
    try:
        used = [field for _, field, _, _ in string.Formatter().parse(template) if field is not None]
        unknown = [field for field in used if field not in values]
        relative = None if unknown else template.format(**values)
    except (ValueError, KeyError, IndexError, AttributeError, TypeError) as err:
        raise DatasetError(f"{source}: {name} {template!r} is not a path template ({err}); expected {expected}") from None
    if unknown:
        raise DatasetError(f"{source}: {name} {template!r} names {{{unknown[0]}}}; expected {expected}")
    return contained_path(root, relative, source=source, field=name, error=DatasetError)


def _describe(features: dict) -> str:
    return ", ".join(f"{k} ({v.get('dtype')} {list(v.get('shape', []))})" for k, v in features.items() if k not in INDEX_FEATURES)


def camera_keys(info: dict) -> list[str]:
    return [k for k, v in info["features"].items() if v.get("dtype") in IMAGE_DTYPES]


def resolve_keys(info: dict, keys: LeRobotKeys, root: Path) -> ResolvedKeys:
    """Check the mapping against the dataset's features; one error names what is missing and what the dataset has."""
    features = info["features"]
    have = _describe(features)
    for what, key, option in (("state", keys.state, "--lerobot-state"), ("action", keys.action, "--lerobot-action")):
        if key not in features:
            raise DatasetError(f"{root}: the {what} key {key!r} is not in the dataset (it has: {have}); name it with {option} KEY")
        shape = tuple(features[key].get("shape", ()))
        if shape != (NUM_JOINTS,):
            raise DatasetError(
                f"{root}: {key!r} has shape {list(shape)}, the policy's {what} has {NUM_JOINTS} joints; "
                f"name a {NUM_JOINTS}-D key with {option} KEY (the dataset has: {have})"
            )
    images = camera_keys(info)
    mapping: dict[str, str] = {}
    for key, camera in keys.cameras.items():
        if key not in images:
            raise DatasetError(
                f"{root}: --lerobot-camera names {key!r}, which is not a camera of the dataset (its cameras: {images or 'none'})"
            )
        mapping[camera] = key
    for key in images:
        name = key.rsplit(".", 1)[-1]
        camera = CAMERA_ALIASES.get(name, name)
        if key not in keys.cameras and camera in CAMERA_NAMES and camera not in mapping:
            mapping[camera] = key
    missing = [c for c in CAMERA_NAMES if c not in mapping]
    if missing:
        raise DatasetError(
            f"{root}: no dataset camera for the policy's {', '.join(missing)} (the dataset's cameras: {images or 'none'}); "
            "map them with --lerobot-camera DATASET_KEY=CAMERA"
        )
    units = keys.units
    if units not in UNITS:
        raise DatasetError(f"units {units!r}: choose one of {', '.join(UNITS)}")
    if units == "auto":
        units = features[keys.state].get("unit", "deg")
        if units not in ("deg", "rad"):
            raise DatasetError(f"{root}: {keys.state!r} records the unit {units!r}; pass --units deg or --units rad")
    return ResolvedKeys(
        cameras={c: mapping[c] for c in CAMERA_NAMES},
        state=keys.state,
        action=keys.action,
        units=units,
        conversion=UnitConversion.for_table(units, JOINT_NAMES, MotorTable.default()),
    )


def to_policy_stats(stats: dict, keys: ResolvedKeys, source: Path | str = STATS_PATH) -> dict[str, dict[str, np.ndarray]]:
    """The dataset's statistics of state and action, in radians: {"state"|"action": {mean, std, min, max[, q01, q99]}}.
    Each entry read must be numbers (a string or a ragged list is one DatasetError naming ``source``, key and field);
    whether they are finite is checked where they are used (`train --norm-stats dataset`), which names them too."""
    out = {}
    fields.mapping(stats, source=source, field="the whole file", error=DatasetError)
    for name, key in (("state", keys.state), ("action", keys.action)):
        entry = stats.get(key)
        if not entry:
            continue
        fields.mapping(entry, source=source, field=key, error=DatasetError)
        for k, v in entry.items():
            try:
                np.asarray(v, dtype=np.float64)
            except (TypeError, ValueError):
                raise DatasetError(f"{source}: {key}.{k} is {str(v)[:80]!r}; expected a list of numbers") from None
        # mean, quantiles and extremes convert as values; std (a spread) only scales, never shifted
        factor = keys.conversion.factor
        converted = {
            k: (
                np.asarray(v, dtype=np.float64).reshape(-1) / np.abs(factor)
                if k == "std"
                else keys.to_robot(np.asarray(v, np.float64).reshape(-1))
            )
            for k, v in entry.items()
            if k != "count" and np.asarray(v).size == NUM_JOINTS
        }
        for low, high in (("min", "max"), ("q01", "q99")):  # a mirrored joint swaps its ends
            if low in converted and high in converted:
                converted[low], converted[high] = np.minimum(converted[low], converted[high]), np.maximum(converted[low], converted[high])
        if all(v.shape == (NUM_JOINTS,) for v in converted.values()) and {"mean", "std"} <= set(converted):
            out[name] = {k: v.astype(np.float32) for k, v in converted.items()}
    return out


def aggregate_episode_stats(per_episode: list[dict]) -> dict:
    """v2.1's per-episode stats -> dataset stats (count-weighted mean and pooled variance, min of mins, max of maxes)."""
    out: dict[str, dict[str, np.ndarray]] = {}
    keys = set().union(*(s.keys() for s in per_episode)) if per_episode else set()
    for key in keys:
        entries = [s[key] for s in per_episode if key in s and {"mean", "std", "count"} <= set(s[key])]
        if not entries:
            continue
        counts = np.array([float(np.asarray(e["count"]).reshape(-1)[0]) for e in entries])
        means = np.stack([np.asarray(e["mean"], np.float64) for e in entries])
        stds = np.stack([np.asarray(e["std"], np.float64) for e in entries])
        w = (counts / counts.sum()).reshape(-1, *([1] * (means.ndim - 1)))
        mean = (w * means).sum(0)
        var = (w * (stds**2 + (means - mean) ** 2)).sum(0)
        out[key] = {"mean": mean, "std": np.sqrt(var), "count": np.array([counts.sum()])}
        if all("min" in e and "max" in e for e in entries):
            out[key]["min"] = np.min([np.asarray(e["min"]) for e in entries], axis=0)
            out[key]["max"] = np.max([np.asarray(e["max"]) for e in entries], axis=0)
    return out
