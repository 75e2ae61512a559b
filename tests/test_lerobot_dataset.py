"""LeRobot datasets here: our v3.0 writer and the v2.1/v3.0 reader (real parquet, real H.264), key mapping, units,
errors, the dataset's own stats in training normalization, and `collect --format lerobot` on a real sim run.
The cross-check against LeRobot's own reader and writer is tests/test_lerobot_crosscheck.py."""

import json
import math

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from kinrt_edge.cli import app
from kinrt_edge.core.joints import CAMERA_NAMES, DELTA_MASK, GRIPPER_INDICES
from kinrt_edge.data.dataset import DatasetError, DatasetMeta, Episode
from kinrt_edge.data.dataset_sources import open_dataset
from kinrt_edge.data.lerobot_format import LeRobotKeys
from kinrt_edge.data.lerobot_writer import LeRobotWriter
from kinrt_edge.data.video import video_info, write_video

DIY_CAMERAS = ("observation.images.cam_high", "observation.images.cam_left_wrist", "observation.images.cam_right_wrist")


def synthetic_episodes(rng, lengths=(9, 12), size=32, scale=1.0, width=None):
    episodes = []
    for e, n in enumerate(lengths):
        images = {
            c: np.broadcast_to(rng.integers(20, 235, (n, 1, 1, 3)), (n, size, width or size, 3)).astype(np.uint8).copy()
            for c in CAMERA_NAMES
        }
        state = (rng.normal(size=(n, 14)) * scale).astype(np.float32)
        actions = (rng.normal(size=(n, 14)) * scale).astype(np.float32)
        episodes.append(Episode(images, state, actions, "pick_box", "Put the pill box into the center of the notebook.", 100 + e, True))
    return episodes


def write_v21(root, episodes, fps=20, cameras=DIY_CAMERAS, png_cameras=()):
    """A LeRobot v2.1 dataset by this test's own hand, following LeRobot's v2.1 layout as its v2.1 -> v3.0
    converter reads it (info.json templates, episodes/tasks/episodes_stats .jsonl, one parquet and mp4 per episode)."""
    height, width = episodes[0].images[CAMERA_NAMES[0]].shape[1:3]
    names = [f"joint{i}" for i in range(14)]
    features = {
        "observation.state": {"dtype": "float32", "shape": [14], "names": names},
        "action": {"dtype": "float32", "shape": [14], "names": names},
        **{
            k: {"dtype": "image" if k in png_cameras else "video", "shape": [height, width, 3], "names": ["height", "width", "channels"]}
            for k in cameras
        },
        **{
            k: {"dtype": d, "shape": [1], "names": None}
            for k, d in [
                ("timestamp", "float32"),
                ("frame_index", "int64"),
                ("episode_index", "int64"),
                ("index", "int64"),
                ("task_index", "int64"),
            ]
        },
    }
    info = {
        "codebase_version": "v2.1",
        "robot_type": "diyrobot",
        "total_episodes": len(episodes),
        "total_frames": sum(e.num_frames for e in episodes),
        "total_tasks": 1,
        "total_videos": len(episodes) * len(cameras),
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": features,
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": episodes[0].prompt}) + "\n")
    lines, stats, start = [], [], 0
    for e, ep in enumerate(episodes):
        n = ep.num_frames
        lines.append(json.dumps({"episode_index": e, "tasks": [ep.prompt], "length": n}))
        vec = lambda x: pa.array(x.tolist(), pa.list_(pa.float32()))
        table = pa.table(
            {
                "observation.state": vec(ep.state),
                "action": vec(ep.actions),
                "timestamp": pa.array(np.arange(n, dtype=np.float32) / fps),
                "frame_index": pa.array(np.arange(n)),
                "episode_index": pa.array(np.full(n, e)),
                "index": pa.array(np.arange(start, start + n)),
                "task_index": pa.array(np.zeros(n, np.int64)),
            }
        )
        for key in png_cameras:  # LeRobot's "image" features: PNG bytes in the parquet
            camera = CAMERA_NAMES[cameras.index(key)]
            png = [cv2.imencode(".png", cv2.cvtColor(f, cv2.COLOR_RGB2BGR))[1].tobytes() for f in ep.images[camera]]
            table = table.append_column(
                key, pa.array([{"bytes": b, "path": None} for b in png], pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
            )
        (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(table, root / "data" / "chunk-000" / f"episode_{e:06d}.parquet")
        for key, camera in zip(cameras, CAMERA_NAMES):
            if key in png_cameras:
                continue
            (root / "videos" / "chunk-000" / key).mkdir(parents=True, exist_ok=True)
            write_video(root / "videos" / "chunk-000" / key / f"episode_{e:06d}.mp4", ep.images[camera], fps)
        per = {
            k: {"mean": v.mean(0).tolist(), "std": v.std(0).tolist(), "min": v.min(0).tolist(), "max": v.max(0).tolist(), "count": [n]}
            for k, v in (("observation.state", ep.state), ("action", ep.actions))
        }
        stats.append(json.dumps({"episode_index": e, "stats": per}))
        start += n
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    (root / "meta" / "episodes_stats.jsonl").write_text("\n".join(stats) + "\n")
    return root


def in_robot_units(x, scale):
    """What the reader makes of ``x``: ``scale`` 1 (radians) as it is; else degrees, a gripper's as its motor angle
    (the shipped table's 50 motor rad per metre of travel)."""
    x = np.asarray(x, np.float64)
    if scale == 1.0:
        return x.astype(np.float32)
    per_joint = np.where(np.isin(np.arange(x.shape[-1]), GRIPPER_INDICES), scale / 50.0, scale)
    return (x * per_joint).astype(np.float32)


def assert_same_episodes(dataset, episodes, *, scale=1.0, pixel_tol=4.0):
    assert [e.num_frames for e in dataset.episodes] == [e.num_frames for e in episodes]
    for (info, got), want in zip(dataset.iter_episodes(), episodes):
        np.testing.assert_allclose(got.state, in_robot_units(want.state, scale), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(got.actions, in_robot_units(want.actions, scale), rtol=1e-6, atol=1e-7)
        assert got.prompt == want.prompt and info.task == "pick_box"
        for camera in CAMERA_NAMES:
            assert np.abs(got.images[camera].astype(int) - want.images[camera]).mean() < pixel_tol, camera


def test_our_v30_writer_round_trips_through_our_reader(tmp_path):
    episodes = synthetic_episodes(np.random.default_rng(0))
    writer = LeRobotWriter(tmp_path / "ds", DatasetMeta(control_hz=20.0, image_size=32))
    for ep in episodes:
        writer.add(ep)
    root = writer.finish()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # staged in a hidden sibling, then renamed
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == 21 and info["fps"] == 20
    video = video_info(root / "videos" / "observation.images.base_0_rgb" / "chunk-000" / "file-000.mp4")
    assert (video.codec, video.pix_fmt, video.frames) == ("h264", "yuv420p", 21)  # both episodes in one file
    dataset = open_dataset(root)
    assert_same_episodes(dataset, episodes)  # radians recorded ("unit": "rad"), so read back unscaled
    assert [e.seed for e in dataset.episodes] == [100, 101]
    state = np.concatenate([e.state for e in episodes]).astype(np.float64)
    assert np.allclose(dataset.stats["state"]["mean"], state.mean(0), atol=1e-6)
    assert np.allclose(dataset.stats["state"]["q99"], np.quantile(state, 0.99, 0), atol=1e-6)
    assert dataset.frame(15).action_chunk.shape == (50, 14)


def test_a_failed_write_leaves_nothing(tmp_path):
    writer = LeRobotWriter(tmp_path / "ds", DatasetMeta(control_hz=20.0, image_size=32))
    writer.add(synthetic_episodes(np.random.default_rng(1), lengths=(5,))[0])
    bad = synthetic_episodes(np.random.default_rng(2), lengths=(5,), size=16)[0]
    with pytest.raises(DatasetError, match="frames are"):
        writer.add(bad)
    writer.abort()
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(DatasetError, match="choose a new folder"):
        LeRobotWriter(tmp_path / "full", DatasetMeta(control_hz=20.0, image_size=32))


def test_v21_in_degrees_with_diyrobot_camera_names_reads_as_radians(tmp_path):
    episodes = synthetic_episodes(np.random.default_rng(3), scale=40.0)  # degrees, as the DIYRobot records
    root = write_v21(tmp_path / "diy", episodes)
    dataset = open_dataset(root)  # cam_high -> base_0_rgb etc., units auto -> degrees
    assert dataset.meta.control_hz == 20.0 and dataset.meta.image_size == 32
    assert_same_episodes(dataset, episodes, scale=math.pi / 180)
    state = np.concatenate([e.state for e in episodes]).astype(np.float64)
    # episodes_stats pooled, converted like the values (a gripper's motor degrees to metres of travel)
    assert np.allclose(dataset.stats["state"]["mean"], in_robot_units(state.mean(0), math.pi / 180), atol=1e-5)
    assert np.allclose(dataset.stats["state"]["std"], in_robot_units(state.std(0), math.pi / 180), atol=1e-5)
    resized = open_dataset(root, image_size=16)  # the training preset's size: resize-with-pad
    assert resized.load_episode(0).images["base_0_rgb"].shape == (9, 16, 16, 3)
    with pytest.raises(DatasetError, match="too far for radians.*--units deg"):
        open_dataset(root, keys=LeRobotKeys(units="rad")).load_episode(0)


def test_missing_keys_name_what_the_dataset_has(tmp_path):
    root = write_v21(tmp_path / "diy", synthetic_episodes(np.random.default_rng(4), lengths=(4,)))
    with pytest.raises(DatasetError, match=r"'observation.joints' is not in the dataset \(it has: observation.state .*--lerobot-state"):
        open_dataset(root, keys=LeRobotKeys(state="observation.joints"))
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"]["observation.images.top"] = info["features"].pop("observation.images.cam_high")
    (root / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"no dataset camera for the policy's base_0_rgb.*observation.images.top.*--lerobot-camera"):
        open_dataset(root)
    mapped = open_dataset(root, keys=LeRobotKeys(cameras={"observation.images.top": "base_0_rgb"}))
    assert mapped.keys.cameras["base_0_rgb"] == "observation.images.top"


def test_training_uses_the_datasets_own_stats_when_asked(tmp_path):
    pytest.importorskip("torch")
    from export.train import training_stats
    from kinrt_edge.core.transforms import relative_to_state

    episodes = synthetic_episodes(np.random.default_rng(5), scale=30.0)
    dataset = open_dataset(write_v21(tmp_path / "diy", episodes))
    state = np.concatenate([e.state for _, e in dataset.iter_episodes(images=False)])
    actions = np.concatenate([e.actions for _, e in dataset.iter_episodes(images=False)])
    relative = relative_to_state(actions[:, None], state, DELTA_MASK)
    dataset.stats["state"]["mean"] = dataset.stats["state"]["mean"] + 0.5  # so "the dataset's" is not "computed" by accident
    computed_s, computed_a = training_stats(dataset, tmp_path, state, relative, DELTA_MASK, "computed")
    given_s, given_a = training_stats(dataset, tmp_path, state, relative, DELTA_MASK, "dataset")
    assert np.allclose(given_s.mean, dataset.stats["state"]["mean"]) and not np.allclose(given_s.mean, computed_s.mean)
    assert np.array_equal(given_s.q01, computed_s.q01)  # v2.1 stats hold no quantiles: those stay computed
    gripper = ~np.asarray(DELTA_MASK)
    assert np.allclose(given_a.mean[gripper], dataset.stats["action"]["mean"][gripper])
    assert np.array_equal(given_a.mean[~gripper], computed_a.mean[~gripper])  # delta joints: always computed


def test_collect_format_lerobot_on_a_sim_run(tmp_path):
    out = tmp_path / "lr"
    result = CliRunner().invoke(
        app, ["collect", "--task", "press_button", "--episodes", "1", "-o", str(out), "--image-size", "16", "--format", "lerobot"]
    )
    assert result.exit_code == 0, result.output
    dataset = open_dataset(out)
    (info, episode) = next(dataset.iter_episodes())
    assert info.task == "press_button" and info.success and episode.num_frames > 10
    assert episode.images["base_0_rgb"].shape == (episode.num_frames, 16, 16, 3) and episode.images["base_0_rgb"].std() > 3
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())
    bad = CliRunner().invoke(app, ["collect", "--task", "press_button", "--episodes", "1", "-o", str(tmp_path / "x"), "--format", "hdf5"])
    assert bad.exit_code == 1 and "choose one of kinrt, lerobot" in bad.output


def test_image_features_png_in_parquet_read_losslessly(tmp_path):
    episodes = synthetic_episodes(np.random.default_rng(6), lengths=(5, 4))
    dataset = open_dataset(write_v21(tmp_path / "diy", episodes, png_cameras=(DIY_CAMERAS[1],)))
    for (_, got), want in zip(dataset.iter_episodes(), episodes):
        assert np.array_equal(got.images["left_wrist_0_rgb"], want.images["left_wrist_0_rgb"])  # PNG: exact
        assert np.abs(got.images["base_0_rgb"].astype(int) - want.images["base_0_rgb"]).mean() < 4  # H.264


def test_non_square_cameras_are_resized_with_pad_to_the_policys_size(tmp_path):
    episodes = synthetic_episodes(np.random.default_rng(7), lengths=(4,), size=24, width=32)  # 4:3, as the DIYRobot's 640x480
    root = write_v21(tmp_path / "diy", episodes)
    with pytest.raises(DatasetError, match="not square of one size.*give the image size"):
        open_dataset(root).load_episode(0)
    frames = open_dataset(root, image_size=16).load_episode(0).images["base_0_rgb"]
    assert frames.shape == (4, 16, 16, 3)
    assert frames[:, :2].max() == 0 and frames[:, -2:].max() == 0  # black bars above and below, as the runtime pads
    assert np.abs(frames[:, 8, 8].astype(int) - episodes[0].images["base_0_rgb"][:, 12, 16]).max() < 8  # the picture inside
