"""A LeRobot dataset is read only from inside its folder and every meta field read is typed:
each bad value is one DatasetError naming the file, the field and the value. Real datasets in tmp_path, written by
test_lerobot_dataset's v2.1 writer."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_lerobot_dataset import synthetic_episodes, write_v21

from kinrt_edge.core.errors import KinRTError
from kinrt_edge.data.dataset import DatasetError
from kinrt_edge.data.dataset_sources import open_dataset

EPISODE0 = Path("data/chunk-000/episode_000000.parquet")
CAM = "observation.images.cam_high"


def dataset(tmp_path: Path, lengths=(4,)) -> Path:
    return write_v21(tmp_path / "ds", synthetic_episodes(np.random.default_rng(7), lengths=lengths))


def edit_info(root: Path, edit) -> None:
    path = root / "meta" / "info.json"
    path.write_text(json.dumps(edit(json.loads(path.read_text()))))


def outside_copy(root: Path) -> Path:
    """The dataset's own files, valid, outside its folder: a reader that followed a path out would succeed."""
    outside = root.parent / "elsewhere"
    shutil.copytree(root, outside)
    return outside


def load_all(root: Path):
    ds = open_dataset(root)
    return [ep for _, ep in ds.iter_episodes()]


# --------------------------------------------------------------------------------- templates stay in the folder


@pytest.mark.parametrize("field", ["data_path", "video_path"])
@pytest.mark.parametrize("how", ["absolute", "dotdot", "symlink"])
def test_a_template_leading_outside_the_dataset_is_refused(tmp_path, field, how):
    root = dataset(tmp_path)
    outside = outside_copy(root)
    template = json.loads((root / "meta" / "info.json").read_text())[field]
    if how == "absolute":
        value = f"{outside}/{template}"
    elif how == "dotdot":
        value = f"../elsewhere/{template}"
    else:
        top = template.split("/")[0]  # data/ or videos/: replaced by a link to the outside copy's
        shutil.rmtree(root / top)
        (root / top).symlink_to(outside / top)
        value = template
    edit_info(root, lambda info: {**info, field: value})
    with pytest.raises(DatasetError) as err:
        load_all(root)
    message = str(err.value)
    assert "info.json" in message and field in message and ("leads outside" in message or "is absolute" in message), message


@pytest.mark.parametrize(
    "template, says",
    [
        ("videos/chunk-{episode_chunk:03d}/{video_key/episode_{episode_index:06d}.mp4", "is not a path template"),
        ("videos/{0}/episode_{episode_index:06d}.mp4", "names {0}"),
        ("videos/{}/episode_{episode_index:06d}.mp4", "names {}"),
        ("videos/{camera}/episode_{episode_index:06d}.mp4", "names {camera}"),
        ("videos/{video_key.__class__}/episode_{episode_index:06d}.mp4", "names {video_key.__class__}"),
        ("videos/{episode_index:zz}.mp4", "is not a path template"),
        (["videos"], "expected a path template"),
    ],
    ids=["unclosed", "positional", "empty", "unknown", "attribute", "bad-spec", "list"],
)
def test_a_bad_video_template_is_one_error_naming_file_and_field(tmp_path, template, says):
    root = dataset(tmp_path)
    edit_info(root, lambda info: {**info, "video_path": template})
    with pytest.raises(
        DatasetError, match=r"meta/info.json: video_path .*" + says.replace("{", r"\{").replace("}", r"\}").replace(".", r"\.")
    ):
        open_dataset(root)  # refused on opening, before any episode is read


# ------------------------------------------------------------------------------------------- rows and meta typed


def rewrite_state(root: Path, rows: list) -> None:
    path = root / EPISODE0
    table = pq.read_table(path)
    index = table.column_names.index("observation.state")
    pq.write_table(table.set_column(index, "observation.state", pa.array(rows, pa.list_(pa.float32()))), path)


@pytest.mark.parametrize(
    "rows, says",
    [
        ([None] + [[0.0] * 14] * 3, "null rows"),
        ([[0.0] * 13] + [[0.0] * 14] * 3, "rows of \\[13, 14\\] values"),
        ([[None] + [0.0] * 13] + [[0.0] * 14] * 3, "null values"),
    ],
    ids=["null-row", "ragged", "null-value"],
)
def test_a_null_or_ragged_state_row_is_one_error(tmp_path, rows, says):
    root = dataset(tmp_path)
    rewrite_state(root, rows)
    with pytest.raises(DatasetError, match=rf"episode_000000.parquet: column 'observation.state' .*{says}"):
        open_dataset(root).load_episode(0)


def test_cluster_on_a_ragged_dataset_prints_one_line(tmp_path):
    from typer.testing import CliRunner

    from kinrt_edge.cli import app

    root = dataset(tmp_path)
    rewrite_state(root, [[0.0] * 13] + [[0.0] * 14] * 3)
    result = CliRunner().invoke(app, ["cluster", str(root), "-o", str(tmp_path / "labels.json")])
    assert result.exit_code == 1 and "cannot reshape" not in result.output, result.output
    assert "rows of [13, 14] values" in " ".join(result.output.split())


@pytest.mark.parametrize(
    "edit, field",
    [
        (lambda i: [i], "the whole file"),
        (lambda i: {**i, "fps": "x"}, "fps"),
        (lambda i: {**i, "fps": 0}, "fps"),
        (lambda i: {**i, "fps": True}, "fps"),
        (lambda i: {**i, "chunks_size": 2.5}, "chunks_size"),
        (lambda i: {**i, "codebase_version": ["v2.1"]}, "codebase_version"),
        (lambda i: {**i, "features": "x"}, "features"),
        (lambda i: {**i, "features": {**i["features"], "action": "x"}}, "features.action"),
        (lambda i: {**i, "features": {**i["features"], "action": {"dtype": "float32", "shape": "14"}}}, "features.action.shape"),
        (lambda i: {**i, "features": {**i["features"], CAM: {"dtype": None, "shape": [32, 32, 3]}}}, f"features.{CAM}.dtype"),
    ],
    ids=["list", "fps-str", "fps-0", "fps-bool", "chunks-2.5", "version-list", "features-str", "feature-str", "shape-str", "dtype-null"],
)
def test_a_meta_field_of_the_wrong_type_is_one_error(tmp_path, edit, field):
    root = dataset(tmp_path)
    edit_info(root, edit)
    with pytest.raises(DatasetError) as err:
        open_dataset(root)
    assert "meta/info.json" in str(err.value) and f"{field} is" in str(err.value), str(err.value)


@pytest.mark.parametrize(
    "edit, field",
    [
        (lambda r: {**r, "length": "4"}, "length"),
        (lambda r: {**r, "length": 4.5}, "length"),
        (lambda r: {**r, "episode_index": None}, "episode_index"),
        (lambda r: {**r, "tasks": "pick"}, "tasks"),
    ],
    ids=["length-str", "length-float", "index-null", "tasks-str"],
)
def test_an_episode_row_of_the_wrong_type_is_one_error(tmp_path, edit, field):
    root = dataset(tmp_path)
    path = root / "meta" / "episodes.jsonl"
    path.write_text(json.dumps(edit(json.loads(path.read_text()))) + "\n")
    with pytest.raises(DatasetError, match=rf"meta/episodes.jsonl: .*{field} is"):
        open_dataset(root)


# ---------------------------------------------------------------------- `train --norm-stats dataset`: NaN refused early


def stats_file(root: Path, edit) -> None:
    """meta/stats.json (v3.0's form) with the pooled v2.1 stats, edited."""
    ds = open_dataset(root)
    del ds
    lines = [json.loads(x) for x in (root / "meta" / "episodes_stats.jsonl").read_text().splitlines()]
    stats = {k: {f: v for f, v in lines[0]["stats"][k].items()} for k in ("observation.state", "action")}
    (root / "meta" / "stats.json").write_text(json.dumps(edit(stats)))


@pytest.mark.parametrize(
    "key, field, value, says",
    [
        ("observation.state", "mean", float("nan"), "holds NaN/inf"),
        ("observation.state", "std", float("inf"), "holds NaN/inf"),
        ("observation.state", "std", 0.0, "is <= 0"),
        ("action", "mean", None, "holds NaN/inf"),  # a gripper: taken from the dataset (delta joints never are)
    ],
    ids=["nan-mean", "inf-std", "zero-std", "null-gripper-mean"],
)
def test_training_on_dataset_stats_refuses_a_nan_where_it_reads_it(tmp_path, key, field, value, says):
    pytest.importorskip("torch")
    from export.train import training_stats
    from kinrt_edge.core.joints import DELTA_MASK, GRIPPER_INDICES
    from kinrt_edge.core.transforms import relative_to_state

    root = dataset(tmp_path, lengths=(6, 5))
    joint = GRIPPER_INDICES[0] if key == "action" else 3

    def edit(stats):
        stats[key][field][joint] = value
        return stats

    stats_file(root, edit)
    ds = open_dataset(root)
    state = np.concatenate([e.state for _, e in ds.iter_episodes(images=False)])
    actions = np.concatenate([e.actions for _, e in ds.iter_episodes(images=False)])
    relative = relative_to_state(actions[:, None], state, DELTA_MASK)
    training_stats(ds, root, state, relative, DELTA_MASK, "computed")  # computed stats never read the dataset's
    with pytest.raises(KinRTError, match=rf"meta/stats.json: {key}.{field} {says} at joints \[{joint}\]"):
        training_stats(ds, root, state, relative, DELTA_MASK, "dataset")


def test_stats_that_are_not_numbers_are_one_error(tmp_path):
    root = dataset(tmp_path)
    stats_file(root, lambda s: {**s, "action": {**s["action"], "std": "wide"}})
    with pytest.raises(DatasetError, match=r"meta/stats.json: action.std is 'wide'; expected a list of numbers"):
        open_dataset(root)


# ------------------------------------------------------------------------------------------------------- fuzzing

JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats(allow_nan=True) | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=6,
)
TEMPLATES = st.sampled_from(
    [
        "../elsewhere/data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "{video_key}/../../elsewhere/videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "/dev/zero",
        "link/episode_{episode_index:06d}.parquet",
        "{video_key",
        "{0}",
        "{episode_index!r}",
        "{episode_index:{video_key}}",
        "",
        "a\0b",
    ]
)
INFO_FIELDS = ["codebase_version", "fps", "chunks_size", "features", "data_path", "video_path"]


@pytest.fixture(scope="module")
def fuzz_dataset(tmp_path_factory):
    root = write_v21(tmp_path_factory.mktemp("fuzz") / "ds", synthetic_episodes(np.random.default_rng(8), lengths=(3,)))
    outside = outside_copy(root)
    (root / "link").symlink_to(outside / "data" / "chunk-000")
    # the outside copy's state rows are all this value: reading them would put it in the result
    table = pq.read_table(outside / EPISODE0)
    rows = pa.array([[OUTSIDE_VALUE] * 14] * table.num_rows, pa.list_(pa.float32()))
    pq.write_table(table.set_column(table.column_names.index("observation.state"), "observation.state", rows), outside / EPISODE0)
    return root


OUTSIDE_VALUE = 1234.5


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=st.dictionaries(st.sampled_from(INFO_FIELDS), TEMPLATES | JSON, max_size=3))
def test_fuzzed_info_json_gives_only_project_errors_and_never_reads_outside(fuzz_dataset, edits):
    root = fuzz_dataset
    info_path = root / "meta" / "info.json"
    original = info_path.read_text()
    info_path.write_text(json.dumps({**json.loads(original), **edits}))
    try:
        ds = open_dataset(root)
        episode = ds.load_episode(0)
    except KinRTError:
        return
    finally:
        info_path.write_text(original)
    assert not np.any(np.abs(episode.state) > 10), "the state came from outside the dataset"  # 1234.5 deg: 21.5 rad
