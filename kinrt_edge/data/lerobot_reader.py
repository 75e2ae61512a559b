"""A LeRobot v2.1 / v3.0 dataset (parquet + mp4) read as demonstrations: the same view `cluster` and `train` use.

`LeRobotDemoDataset` is a `DemoDataset`: episodes, frames, action chunks and the frame table work as for this
project's own format. Vectors are converted to radians (`lerobot_format.LeRobotKeys.units`), camera frames are
decoded with PyAV and brought to ``image_size`` with the runtime's resize-with-pad, and ``stats`` holds the
dataset's own statistics (``meta/stats.json``, or v2.1's ``episodes_stats.jsonl`` pooled) in the policy's units.
The layout is documented in `kinrt_edge.data.lerobot_format`.
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from kinrt_edge.core import json_fields as fields
from kinrt_edge.core.joints import CAMERA_NAMES
from kinrt_edge.core.tasks import task_of_prompt
from kinrt_edge.core.transforms import resize_with_pad
from kinrt_edge.data import lerobot_format as fmt
from kinrt_edge.data.dataset import DatasetError, DatasetMeta, DemoDataset, Episode, EpisodeInfo, check_episode
from kinrt_edge.data.video import VideoError, read_video

MAX_RADIANS = 2 * np.pi + 0.5  # a joint beyond this read as radians was most likely recorded in degrees


def _vectors(table: pa.Table, key: str, path: Path) -> np.ndarray:
    """One row of numbers per frame, all of one length: a null row, a null value or a ragged row is one DatasetError."""
    column = table.column(key).combine_chunks()
    if not (pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or pa.types.is_large_list(column.type)):
        raise DatasetError(f"{path}: column {key!r} is {column.type}, expected a list of numbers per frame")
    if not (pa.types.is_integer(column.type.value_type) or pa.types.is_floating(column.type.value_type)):
        raise DatasetError(f"{path}: column {key!r} is {column.type}, expected a list of numbers per frame")
    if column.null_count:
        raise DatasetError(f"{path}: column {key!r} has {column.null_count} null rows; expected a list of numbers per frame")
    values = column.flatten()
    if values.null_count:
        raise DatasetError(f"{path}: column {key!r} holds {values.null_count} null values; expected numbers")
    lengths = set(pc.list_value_length(column).to_pylist())
    if len(lengths) > 1:
        raise DatasetError(f"{path}: column {key!r} has rows of {sorted(lengths)} values; expected one length for every frame")
    return values.to_numpy(zero_copy_only=False).reshape(len(column), -1).astype(np.float64)


def _scalar(table: pa.Table, key: str) -> np.ndarray:
    return table.column(key).to_numpy()


def _flag(value, source: Path, field: str) -> bool:
    if not isinstance(value, bool):
        raise DatasetError(f"{source}: {field} is {str(value)[:80]!r}; expected true or false")
    return value


class LeRobotDemoDataset(DemoDataset):
    """Read-only demonstrations from a LeRobot dataset folder (local; nothing is downloaded)."""

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        keys: fmt.LeRobotKeys | None = None,
        image_size: int | None = None,
        include_failed: bool = False,
        cache_episodes: int = 8,
    ):
        self.root = Path(root)
        self.info = fmt.read_info(self.root)
        self.version = self.info["codebase_version"]
        self.keys = fmt.resolve_keys(self.info, keys or fmt.LeRobotKeys(), self.root)
        features = self.info["features"]
        shapes = {tuple(features[self.keys.cameras[c]].get("shape", ())) for c in CAMERA_NAMES}
        native = next(iter(shapes))
        if image_size is None and len(shapes) == 1 and len(native) == 3 and native[0] == native[1]:
            image_size = int(native[0])  # square cameras of one size: kept as they are
        self._image_size = image_size
        self._tables: OrderedDict[Path, pa.Table] = OrderedDict()
        self.tasks_by_index = self._read_tasks()
        episodes, self._locations = self._read_episodes()
        meta = DatasetMeta(control_hz=float(self.info["fps"]), image_size=int(image_size or 0), cameras=CAMERA_NAMES)
        self._show(meta, episodes, include_failed, cache_episodes)
        stats, source = self._read_stats()
        self.stats = fmt.to_policy_stats(stats, self.keys, source) or None
        self.stats_source = {"state": f"{source}: {self.keys.state}", "action": f"{source}: {self.keys.action}"}

    # ------------------------------------------------------------------------------------------------ metadata

    def _jsonl(self, relative: str) -> list[dict]:
        path = self.root / relative
        if not path.is_file():
            raise DatasetError(f"{self.root} is a LeRobot {self.version} dataset without {relative}; the dataset is incomplete")
        try:
            return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        except json.JSONDecodeError as err:
            raise DatasetError(f"{path} is malformed ({err})") from None

    def _parquet(self, relative: str | Path, columns: list[str] | None = None) -> pa.Table:
        path = self.root / relative
        if not path.is_file():
            raise DatasetError(f"{path} is missing; the LeRobot dataset at {self.root} is incomplete")
        try:
            return pq.read_table(path, columns=columns)
        except (OSError, pa.ArrowException, KeyError) as err:
            raise DatasetError(f"{path} is unreadable ({type(err).__name__}: {err})") from None

    def _read_tasks(self) -> dict[int, str]:
        if self.version == "v2.1":
            source = self.root / fmt.V21_TASKS
            rows = [fields.mapping(t, source=source, field="a line", error=DatasetError) for t in self._jsonl(fmt.V21_TASKS)]
            check = dict(source=source, minimum=0, error=DatasetError)
            return {fields.integer(t.get("task_index"), field="task_index", **check): str(t.get("task", "")) for t in rows}
        table = self._parquet(fmt.TASKS_PATH)
        text = next((n for n in table.column_names if n != "task_index"), None)  # "task" or pandas' index column
        if text is None or "task_index" not in table.column_names:
            raise DatasetError(f"{self.root / fmt.TASKS_PATH} has no task column (columns: {table.column_names})")
        return dict(zip(map(int, _scalar(table, "task_index")), map(str, table.column(text).to_pylist())))

    def _read_episodes(self) -> tuple[list[EpisodeInfo], dict[int, dict]]:
        if self.version == "v2.1":
            source = self.root / fmt.V21_EPISODES
            rows = [(source, row) for row in self._jsonl(fmt.V21_EPISODES)]
        else:
            rows = self._v30_episode_rows()
        episodes, locations = [], {}
        chunks_size = self.info.get("chunks_size", 1000)  # typed by read_info
        for source, row in rows:  # each field this reader uses, typed: one error naming the file, field and value
            fields.mapping(row, source=source, field="an episode row", error=DatasetError)
            check = dict(source=source, error=DatasetError)
            index = fields.integer(row.get("episode_index"), field="episode_index", minimum=0, **check)
            length = fields.integer(row.get("length"), field=f"episode {index}'s length", **check)
            tasks = row.get("tasks") or []
            if not isinstance(tasks, list) or not all(isinstance(t, str) for t in tasks):
                raise DatasetError(f"{source}: episode {index}'s tasks is {str(tasks)[:80]!r}; expected a list of strings")
            prompt = tasks[0] if tasks else ""
            if self.version == "v2.1":
                path = fmt.template_path(self.root, self.info, "data_path", episode_chunk=index // chunks_size, episode_index=index)
                data = str(path.relative_to(self.root.resolve()))
            else:
                chunk, file = (
                    fields.integer(row.get(f"data/{k}"), field=f"data/{k}", minimum=0, **check) for k in ("chunk_index", "file_index")
                )
                data = fmt.DATA_PATH.format(chunk_index=chunk, file_index=file)
            location = {"data": data, "row": row}
            locations[index] = location
            seed, success = row.get("kinrt/seed"), row.get("kinrt/success")
            episodes.append(
                EpisodeInfo(
                    index=index,
                    file=location["data"],
                    task=str(row.get("kinrt/task") or task_of_prompt(prompt) or prompt),  # a sim prompt -> its task name
                    prompt=prompt,
                    seed=index if seed is None else fields.integer(seed, field="kinrt/seed", minimum=-(2**63), **check),
                    success=True if success is None else _flag(success, source, "kinrt/success"),
                    num_frames=length,
                )
            )
        if not episodes:
            raise DatasetError(f"{self.root} lists no episodes")
        return sorted(episodes, key=lambda e: e.index), locations

    def _v30_episode_rows(self) -> list[tuple[Path, dict]]:
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(f"{self.root} is a LeRobot v3.0 dataset without meta/episodes/chunk-*/file-*.parquet; it is incomplete")
        rows = []
        for path in files:
            table = self._parquet(path.relative_to(self.root))
            table = table.select([n for n in table.column_names if not n.startswith("stats/")])  # the stats: meta/stats.json
            rows += [(path, row) for row in table.to_pylist()]
        return rows

    def _read_stats(self) -> tuple[dict, Path]:
        """The dataset's statistics as stored, and the file they came from."""
        path = self.root / fmt.STATS_PATH
        if path.is_file():
            try:
                return json.loads(path.read_text()), path
            except (json.JSONDecodeError, UnicodeDecodeError) as err:
                raise DatasetError(f"{path} is malformed ({err})") from None
        pooled = self.root / fmt.V21_EPISODES_STATS
        if self.version == "v2.1" and pooled.is_file():
            per_episode = [
                fields.mapping(e, source=pooled, field="a line", error=DatasetError) for e in self._jsonl(fmt.V21_EPISODES_STATS)
            ]
            try:
                return fmt.aggregate_episode_stats([e.get("stats", {}) for e in per_episode]), pooled
            except (TypeError, ValueError, AttributeError, IndexError) as err:
                raise DatasetError(f"{pooled}: the per-episode statistics are not numbers of one shape ({err})") from None
        return {}, path

    # ------------------------------------------------------------------------------------------------ episodes

    def _table(self, relative: str) -> pa.Table:
        path = self.root / relative
        if path not in self._tables:  # a v3.0 file holds many episodes: read it once, keep the last two
            columns = [self.keys.state, self.keys.action, "episode_index", "frame_index"]
            columns += [self.keys.cameras[c] for c in CAMERA_NAMES if self.info["features"][self.keys.cameras[c]]["dtype"] == "image"]
            self._tables[path] = self._parquet(relative, columns=columns)
            if len(self._tables) > 2:
                self._tables.popitem(last=False)
        return self._tables[path]

    def _read(self, info: EpisodeInfo, images: bool) -> Episode:
        location = self._locations[info.index]
        table = self._table(location["data"])
        rows = table.filter(pc.equal(table.column("episode_index"), info.index))
        order = np.argsort(_scalar(rows, "frame_index"), kind="stable")
        if len(order) != info.num_frames:
            raise DatasetError(
                f"{self.root / location['data']} holds {len(order)} frames of episode {info.index}, the metadata lists "
                f"{info.num_frames}; the dataset is inconsistent"
            )
        state = self.keys.to_robot(_vectors(rows, self.keys.state, self.root / location["data"])[order])
        actions = self.keys.to_robot(_vectors(rows, self.keys.action, self.root / location["data"])[order])
        if self.keys.units == "rad" and np.abs(state).max(initial=0.0) > MAX_RADIANS:
            raise DatasetError(
                f"{self.root}: episode {info.index}'s {self.keys.state!r} reaches {np.abs(state).max():.1f}, too far for radians; "
                "if the dataset is in degrees pass --units deg"
            )
        frames = {c: self._frames(c, info, location, rows, order) for c in CAMERA_NAMES} if images else {}
        episode = Episode(
            images=frames,
            state=state.astype(np.float32),
            actions=actions.astype(np.float32),
            task=info.task,
            prompt=info.prompt,
            seed=info.seed,
            success=info.success,
        )
        check_episode(episode, self.meta, check_images=images)
        return episode

    def _frames(self, camera: str, info: EpisodeInfo, location: dict, rows: pa.Table, order: np.ndarray) -> np.ndarray:
        key = self.keys.cameras[camera]
        if not self._image_size:
            raise DatasetError(
                f"{self.root}: the cameras are not square of one size ({key}: {self.info['features'][key].get('shape')}); "
                "give the image size the policy takes (training passes its preset's)"
            )
        size = self._image_size
        fit = lambda f: f if f.shape == (size, size, 3) else resize_with_pad(f, size)  # per frame, as it is decoded
        if self.info["features"][key]["dtype"] == "image":  # PNG/JPEG bytes in the parquet
            cells = rows.column(key).to_pylist()
            frames = np.stack([fit(self._decode_image(cells[i], key, info)) for i in order])
        else:
            frames = self._video_frames(key, info, location["row"], fit)
        if len(frames) != info.num_frames:
            raise DatasetError(
                f"{self.root}: camera {key!r} has {len(frames)} frames for episode {info.index}, which has {info.num_frames}"
            )
        return frames

    def _decode_image(self, cell: dict | None, key: str, info: EpisodeInfo) -> np.ndarray:
        image = cv2.imdecode(np.frombuffer(cell["bytes"], np.uint8), cv2.IMREAD_COLOR) if cell and cell.get("bytes") else None
        if image is None:
            raise DatasetError(f"{self.root}: episode {info.index}, camera {key!r}: a frame holds no decodable image bytes")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)

    def _video_frames(self, key: str, info: EpisodeInfo, row: dict, fit) -> np.ndarray:
        if self.version == "v2.1":
            chunk = info.index // self.info.get("chunks_size", 1000)
            path = fmt.template_path(self.root, self.info, "video_path", episode_chunk=chunk, video_key=key, episode_index=info.index)
            start, end = 0.0, None
        else:
            try:
                chunk, file = int(row[f"videos/{key}/chunk_index"]), int(row[f"videos/{key}/file_index"])
                start, end = float(row[f"videos/{key}/from_timestamp"]), float(row[f"videos/{key}/to_timestamp"])
            except (KeyError, TypeError, ValueError) as err:
                raise DatasetError(f"{self.root}: episode {info.index} does not say where its {key!r} video is ({err})") from None
            path = fmt.template_path(self.root, self.info, "video_path", video_key=key, chunk_index=chunk, file_index=file)
        try:
            return read_video(path, start, end, transform=fit)
        except VideoError as err:
            raise DatasetError(f"{self.root}: episode {info.index}, camera {key!r}: {err}") from None
