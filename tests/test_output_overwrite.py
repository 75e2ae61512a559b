"""No command replaces what the user has with the wrong kind of file: `calibrate -o`, `cluster -o`, `train -o` and
`collect -o` refuse a file or folder of another kind, byte for byte untouched, and `--force` replaces only their own."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from firmware_bridge.calibration import Calibration
from kinrt_edge.cli import app
from kinrt_edge.data.archetypes import load_labels
from kinrt_edge.data.dataset import DemoDataset
from kinrt_edge.robot.calibration_store import robot_table_path
from kinrt_edge.sim import collect as collection
from tests.test_train import write_demos

runner = CliRunner()
FAST_CALIBRATION = ["--seconds", "1", "--rest-seconds", "0.2", "--yes"]
COLLECT = ["collect", "--task", "press_button", "--episodes", "1", "--image-size", "16"]


def fingerprint(path: Path) -> dict[str, str]:
    """Every file under ``path`` (or the file itself) with its sha256: what must stay byte-identical."""
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    return {str(p.relative_to(path.parent)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def refused(result, *words: str) -> str:
    text = " ".join(result.output.split())  # rich wraps lines
    assert result.exit_code == 1 and "Traceback" not in text, result.output
    for word in words:
        assert word in text, text
    return text


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return write_demos(tmp_path_factory.mktemp("demos"))


@pytest.fixture(scope="module")
def labels(demos, tmp_path_factory):
    path = tmp_path_factory.mktemp("labels") / "labels.npz"
    result = runner.invoke(app, ["cluster", str(demos), "--k", "4", "-o", str(path)])
    assert result.exit_code == 0, result.output
    return path


# --- calibrate ---------------------------------------------------------------------------------------------


def test_calibrate_refuses_the_motor_table_and_any_other_file_before_reading_a_motor(tmp_path, monkeypatch, no_can_leaks):
    monkeypatch.setenv("KINRT_EDGE_CALIBRATION_DIR", str(tmp_path / "calibration"))
    table = tmp_path / "T.toml"
    shutil.copy(robot_table_path("diyrobot", None), table)
    before = fingerprint(table)
    result = runner.invoke(app, ["calibrate", "--robot", "virtual", "--motors", str(table), "-o", str(table), *FAST_CALIBRATION])
    refused(result, "is a motor table, not a calibration file", "choose another -o")
    assert "calibrating" not in result.output  # refused before the bus opened
    assert fingerprint(table) == before

    notes = tmp_path / "notes.toml"
    notes.write_text('title = "my notes"\n')
    before = fingerprint(notes)
    result = runner.invoke(app, ["calibrate", "--robot", "virtual", "--motors", str(table), "-o", str(notes), *FAST_CALIBRATION])
    refused(result, "not a calibration file")
    assert fingerprint(notes) == before

    # No -o: the default place is checked the same way.
    default = tmp_path / "calibration" / "T.toml"
    default.parent.mkdir()
    default.write_bytes(b"\x00 not text")
    before = fingerprint(default)
    result = runner.invoke(app, ["calibrate", "--robot", "virtual", "--motors", str(table), *FAST_CALIBRATION])
    refused(result, "not a calibration file")
    assert fingerprint(default) == before


def test_calibrate_replaces_a_calibration_as_recalibrating_always_did(tmp_path, no_can_leaks):
    table = str(robot_table_path("diyrobot", None))
    path = tmp_path / "cal.toml"
    result = runner.invoke(app, ["calibrate", "--robot", "virtual", "--motors", table, "-o", str(path), *FAST_CALIBRATION])
    assert result.exit_code == 0, result.output
    path.write_text(path.read_text() + "# an old calibration\n")
    result = runner.invoke(app, ["calibrate", "--robot", "virtual", "--motors", table, "-o", str(path), *FAST_CALIBRATION])
    assert result.exit_code == 0, result.output
    assert "# an old calibration" not in path.read_text() and Calibration.read(path).joints


# --- cluster -----------------------------------------------------------------------------------------------


def test_cluster_refuses_another_file_and_replaces_labels_only_with_force(demos, labels, tmp_path):
    weights = tmp_path / "weights.npz"
    np.savez(weights, w=np.ones((3, 3)), labels=np.zeros(3))  # someone's arrays, one of them even named labels
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"PK\x03\x04 someone else's archive")
    for other in (weights, broken):
        before = fingerprint(other)
        for force in ([], ["--force"]):
            refused(
                runner.invoke(app, ["cluster", str(demos), "--k", "4", "-o", str(other), *force]), "not a labels file", "choose another -o"
            )
            assert fingerprint(other) == before
    folder = tmp_path / "folder"
    (folder / "x").mkdir(parents=True)
    refused(runner.invoke(app, ["cluster", str(demos), "--k", "4", "-o", str(folder), "--force"]), "a folder holding x")

    mine = tmp_path / "labels.npz"
    shutil.copy(labels, mine)
    before = fingerprint(mine)
    refused(runner.invoke(app, ["cluster", str(demos), "--k", "2", "-o", str(mine)]), "already holds a labels file", "--force")
    assert fingerprint(mine) == before
    result = runner.invoke(app, ["cluster", str(demos), "--k", "2", "-o", str(mine), "--force"])
    assert result.exit_code == 0, result.output
    assert load_labels(mine).k == 2

    # A labels file of an older format is still a labels file: --force replaces it (load_labels would refuse it).
    with np.load(labels) as z:
        arrays = dict(z)
    old = tmp_path / "old.npz"
    np.savez(old, **{**arrays, "format_version": np.array(0)})
    result = runner.invoke(app, ["cluster", str(demos), "--k", "3", "-o", str(old), "--force"])
    assert result.exit_code == 0, result.output
    assert load_labels(old).k == 3


# --- train -------------------------------------------------------------------------------------------------


def test_train_refuses_another_file_or_state_and_replaces_a_checkpoint_only_with_force(demos, labels, tmp_path):
    train = ["train", str(demos), "--labels", str(labels), "--preset", "tiny", "--steps", "1", "--batch-size", "2", "--threads", "1"]
    other = tmp_path / "ckpt.pt"
    other.write_text("my own notes\n")
    before = fingerprint(other)
    for force in ([], ["--force"], ["--resume"]):
        refused(runner.invoke(app, [*train, "-o", str(other), *force]), "not a KinRT checkpoint", "choose another -o")
        assert fingerprint(other) == before and not other.with_name("ckpt.pt.state").exists()

    # A foreign file where the checkpoint's .state would go is refused too, even when the checkpoint is absent.
    lone = tmp_path / "new.pt"
    state = tmp_path / "new.pt.state"
    state.write_bytes(b"not a training state")
    before = fingerprint(state)
    for force in ([], ["--force"], ["--resume"]):
        refused(runner.invoke(app, [*train, "-o", str(lone), *force]), "not a training state", "choose another -o")
        assert fingerprint(state) == before and not lone.exists()

    mine = tmp_path / "mine.pt"
    result = runner.invoke(app, ["init-checkpoint", "--preset", "tiny", "-o", str(mine)])
    assert result.exit_code == 0, result.output
    before = fingerprint(mine)
    refused(runner.invoke(app, [*train, "-o", str(mine)]), "already holds a KinRT checkpoint", "--force")
    assert fingerprint(mine) == before
    result = runner.invoke(app, [*train, "-o", str(mine), "--force"])
    assert result.exit_code == 0, result.output
    assert fingerprint(mine) != before and mine.with_name("mine.pt.state").is_file()
    # Its own checkpoint and state: --resume continues them, as it always did.
    result = runner.invoke(app, [*train[:-6], "--steps", "2", "--batch-size", "2", "--threads", "1", "-o", str(mine), "--resume"])
    assert result.exit_code == 0, result.output


# --- collect -----------------------------------------------------------------------------------------------


def test_collect_refuses_another_file_or_folder_even_with_force(tmp_path):
    file = tmp_path / "data"
    file.write_text("not a dataset\n")
    folder = tmp_path / "photos"
    folder.mkdir()
    (folder / "cat.jpg").write_bytes(b"\xff\xd8 a cat")
    for out in (file, folder):
        before = fingerprint(out)
        for extra in ([], ["--force"], ["--format", "lerobot", "--force"]):
            refused(runner.invoke(app, [*COLLECT, "-o", str(out), *extra]), "not a", "choose another -o")
            assert fingerprint(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data", "photos"]  # nothing staged beside them


def test_collect_resumes_or_with_force_replaces_its_own_kind_only(tmp_path):
    out = tmp_path / "data"
    result = runner.invoke(app, [*COLLECT, "-o", str(out)])
    assert result.exit_code == 0, result.output
    # --format lerobot never replaces a kinrt dataset.
    before = fingerprint(out)
    refused(runner.invoke(app, [*COLLECT, "-o", str(out), "--format", "lerobot", "--force"]), "kinrt-edge dataset folder")
    assert fingerprint(out) == before
    result = runner.invoke(app, [*COLLECT, "-o", str(out), "--seed", "7", "--force"])
    assert result.exit_code == 0, result.output
    dataset = DemoDataset(out)
    assert [e.seed for e in dataset.episodes] == [7]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]  # the old one is gone, nothing left beside it

    lerobot = tmp_path / "lr"
    result = runner.invoke(app, [*COLLECT, "-o", str(lerobot), "--format", "lerobot"])
    assert result.exit_code == 0, result.output
    before = fingerprint(lerobot)
    refused(runner.invoke(app, [*COLLECT, "-o", str(lerobot), "--format", "lerobot"]), "already holds a LeRobot dataset", "--force")
    refused(runner.invoke(app, [*COLLECT, "-o", str(lerobot), "--force"]), "a LeRobot dataset folder, not a kinrt-edge dataset folder")
    assert fingerprint(lerobot) == before
    result = runner.invoke(app, [*COLLECT, "-o", str(lerobot), "--format", "lerobot", "--seed", "3", "--force"])
    assert result.exit_code == 0, result.output
    assert fingerprint(lerobot) != before and sorted(p.name for p in tmp_path.iterdir()) == ["data", "lr"]

    # A LeRobot dataset of another robot (its own recordings) is not collect's to replace, --force or not.
    info = lerobot / "meta" / "info.json"
    info.write_text(json.dumps({**json.loads(info.read_text()), "robot_type": "diyrobot"}))
    before = fingerprint(lerobot)
    refused(runner.invoke(app, [*COLLECT, "-o", str(lerobot), "--format", "lerobot", "--force"]), "is a LeRobot dataset folder, not")
    assert fingerprint(lerobot) == before


def test_an_interrupted_forced_collect_leaves_the_old_dataset_as_it_was(tmp_path):
    out = tmp_path / "data"
    result = runner.invoke(app, [*COLLECT, "-o", str(out)])
    assert result.exit_code == 0, result.output
    before = fingerprint(out)

    def interrupt(task, episode, tally):
        raise KeyboardInterrupt  # Ctrl-C after the new dataset's first episode

    replace = collection.check_collect_output(out, "kinrt", force=True)
    with pytest.raises(KeyboardInterrupt):
        collection.collect(out, ["press_button"], 2, image_size=16, seed=5, on_episode=interrupt, replace=replace)
    assert fingerprint(out) == before and sorted(p.name for p in tmp_path.iterdir()) == ["data"]
