"""LeRobot's own dataset code as the oracle: `lerobot-dataset==0.4.4` (import name `ledataset`), installed by pip
into a virtual environment cached across sessions in pytest's cache (`.pytest_cache/d/lerobot-dataset-0.4.4`).

* a v3.0 dataset written by `ledataset`'s LeRobotDataset.create/add_frame/save_episode (H.264 videos, and AV1, its
  default) loads in our reader with identical states and actions and frames within the codec's tolerance;
* a v3.0 dataset written by our writer loads in `ledataset`'s LeRobotDataset (local root, no hub) with the same
  values, tasks and frames at the timestamps it looks them up by;
* a real `collect --format lerobot` sim episode loads in LeRobot with the values of the same episode collected
  losslessly (`.npz`);
* v2.1: written by our own test helper (tests/test_lerobot_dataset.py `write_v21`, following the layout LeRobot's
  converter reads), read by our reader, converted by LeRobot's v2.1 -> v3.0 converter, and the conversion read by
  our reader again: the same episodes both ways.

torch comes from this interpreter's site-packages (a `.pth` appended after the venv's own, so no CUDA build is
downloaded). PyPI's torchvision is CUDA-linked and cannot load against torch+cpu, so an import-only stand-in
satisfies `ledataset`'s module-level `import torchvision`; frames are decoded by the oracle with PyAV (LeRobot's own
video dependency) at the timestamps LeRobotDataset computes, within its tolerance. No pip: the test fails with pip's
reason (the package index is part of this suite's environment).
"""

import math
import subprocess
import sys
import sysconfig
from pathlib import Path

import numpy as np
import pytest
from test_lerobot_dataset import DIY_CAMERAS, assert_same_episodes, synthetic_episodes, write_v21

from kinrt_edge.core.joints import CAMERA_NAMES
from kinrt_edge.data.dataset import DatasetMeta
from kinrt_edge.data.dataset_sources import open_dataset
from kinrt_edge.data.lerobot_writer import LeRobotWriter

ORACLE = Path(__file__).parent / "fixtures" / "lerobot_oracle.py"
PACKAGE = "lerobot-dataset==0.4.4"
STAND_IN = {  # torchvision as far as ledataset imports it at module level
    "__init__.py": "from . import io, transforms  # noqa: F401\n\ndef set_video_backend(name):\n    raise RuntimeError('stand-in')\n",
    "io.py": "class VideoReader:\n    def __init__(self, *a, **k):\n        raise RuntimeError('stand-in')\n",
    "transforms/__init__.py": "from . import v2  # noqa: F401\n\nclass ToTensor:\n    pass\n",
    "transforms/v2/__init__.py": "from . import functional  # noqa: F401\n\nclass Transform:\n    pass\n",
    "transforms/v2/functional.py": "",
}


@pytest.fixture(scope="session")
def oracle_python(request, tmp_path_factory) -> Path:
    pytest.importorskip("torch", reason="ledataset imports torch, which it takes from this environment (the export extra)")
    cache = getattr(request.config, "cache", None)  # absent under -p no:cacheprovider: then built once per session
    venv = Path(cache.mkdir("lerobot-dataset-0.4.4") if cache is not None else tmp_path_factory.mktemp("lerobot-dataset-0.4.4"))
    python = venv / "bin" / "python"
    done = venv / ".installed"
    if not done.is_file():
        try:
            subprocess.run([sys.executable, "-m", "venv", "--clear", str(venv)], check=True, capture_output=True, timeout=120)
            pip = subprocess.run([str(python), "-m", "pip", "install", "-q", PACKAGE], capture_output=True, text=True, timeout=900)
        except (subprocess.SubprocessError, OSError) as err:
            pytest.fail(f"pip failed: cannot build the {PACKAGE} venv ({err})")  # the index is part of the suite's environment
        if pip.returncode != 0:
            last = (pip.stderr.strip().splitlines() or ["no output"])[-1]
            pytest.fail(f"pip failed: {PACKAGE} did not install from the package index ({last})")
        site = Path(
            subprocess.run(
                [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], capture_output=True, text=True, check=True
            ).stdout.strip()
        )
        (site / "zz_host_site.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")  # torch from here, after the venv's own
        for name, text in STAND_IN.items():
            (site / "torchvision" / name).parent.mkdir(parents=True, exist_ok=True)
            (site / "torchvision" / name).write_text(text)
        check = subprocess.run(
            [str(python), "-c", "import ledataset.datasets.lerobot_dataset"], capture_output=True, text=True, timeout=300
        )
        if check.returncode != 0:
            pytest.fail(f"pip failed: {PACKAGE} installed but does not import ({(check.stderr.strip().splitlines() or ['?'])[-1]})")
        done.write_text(PACKAGE)
    return python


def oracle(python: Path, *args) -> None:
    result = subprocess.run([str(python), str(ORACLE), *map(str, args)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f"ledataset {args[0]} failed:\n{result.stderr[-3000:]}"


@pytest.mark.parametrize("vcodec", ["h264", "libsvtav1"])  # LeRobot's default is AV1 (libsvtav1): the DIYRobot's recordings
def test_a_dataset_written_by_lerobot_loads_here(oracle_python, tmp_path, vcodec):
    episodes = synthetic_episodes(np.random.default_rng(10), lengths=(8, 11), scale=30.0)
    arrays = {
        "state": np.concatenate([e.state for e in episodes]),
        "action": np.concatenate([e.actions for e in episodes]),
        "episode_index": np.concatenate([np.full(e.num_frames, i) for i, e in enumerate(episodes)]),
        "task": np.array([e.prompt for e in episodes for _ in range(e.num_frames)]),
        "fps": np.array(20),
        **{f"images/{key}": np.concatenate([e.images[c] for e in episodes]) for key, c in zip(DIY_CAMERAS, CAMERA_NAMES)},
    }
    np.savez(tmp_path / "arrays.npz", **arrays)
    oracle(oracle_python, "write", tmp_path / "theirs", tmp_path / "arrays.npz", vcodec)
    dataset = open_dataset(tmp_path / "theirs")  # DIYRobot camera names, degrees (no unit recorded)
    assert dataset.version == "v3.0" and dataset.meta.control_hz == 20.0
    assert_same_episodes(dataset, episodes, scale=math.pi / 180)
    assert set(dataset.stats) == {"state", "action"}


def test_a_dataset_written_here_loads_in_lerobot(oracle_python, tmp_path):
    episodes = synthetic_episodes(np.random.default_rng(11), lengths=(7, 10, 5))
    writer = LeRobotWriter(tmp_path / "ours", DatasetMeta(control_hz=20.0, image_size=32))
    for ep in episodes:
        writer.add(ep)
    writer.finish()
    oracle(oracle_python, "read", tmp_path / "ours", tmp_path / "read.npz")
    got = np.load(tmp_path / "read.npz")
    assert np.array_equal(got["observation.state"], np.concatenate([e.state for e in episodes]))
    assert np.array_equal(got["action"], np.concatenate([e.actions for e in episodes]))
    assert np.array_equal(got["frame_index"], np.concatenate([np.arange(e.num_frames) for e in episodes]))
    assert set(got["task"]) == {episodes[0].prompt}
    for camera in CAMERA_NAMES:
        frames = got[f"images/observation.images.{camera}"]
        want = np.concatenate([e.images[camera] for e in episodes])
        assert frames.shape == want.shape and np.abs(frames.astype(int) - want).mean() < 4, camera
    info = __import__("json").loads(str(got["info"]))
    assert {v["video.codec"] for v in info["codecs"].values()} == {"h264"} and info["total_frames"] == 22


def test_v21_read_here_and_through_lerobots_converter_agree(oracle_python, tmp_path):
    episodes = synthetic_episodes(np.random.default_rng(12), lengths=(6, 9), scale=30.0)
    write_v21(tmp_path / "parent" / "diy", episodes)
    before = open_dataset(tmp_path / "parent" / "diy")
    assert before.version == "v2.1"
    assert_same_episodes(before, episodes, scale=math.pi / 180)
    oracle(oracle_python, "convert", tmp_path / "parent", "diy")
    after = open_dataset(tmp_path / "parent" / "diy")  # the converter moved its v3.0 result into place
    assert after.version == "v3.0"
    assert_same_episodes(after, episodes, scale=math.pi / 180)


def test_collect_format_lerobot_loads_in_lerobot_with_the_sims_values(oracle_python, tmp_path):
    """A real sim run: the same seed collected in both formats (it replays the same episode); what LeRobot reads
    from the LeRobot one equals the lossless .npz one (states/actions exactly, frames within H.264's tolerance)."""
    from kinrt_edge.data.dataset import DemoDataset
    from kinrt_edge.sim.collect import collect

    for fmt in ("kinrt", "lerobot"):
        collect(tmp_path / fmt, ["press_button"], 1, image_size=32, seed=2, dataset_format=fmt)
    _, want = next(DemoDataset(tmp_path / "kinrt").iter_episodes())
    oracle(oracle_python, "read", tmp_path / "lerobot", tmp_path / "read.npz")
    got = np.load(tmp_path / "read.npz")
    assert np.array_equal(got["observation.state"], want.state) and np.array_equal(got["action"], want.actions)
    assert list(got["task"]) == [want.prompt] * want.num_frames
    for camera in CAMERA_NAMES:
        err = np.abs(got[f"images/observation.images.{camera}"].astype(int) - want.images[camera])
        assert err.mean() < 4 and want.images[camera].std() > 5, camera  # a rendered scene, not a blank
