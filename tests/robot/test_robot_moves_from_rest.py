"""The main job on the robot: from its rest pose, the arms reach the start pose and then follow the policy.

Both shipped tables (Damiao motors on SocketCAN; RobStride motors behind real "AT" bytes on pseudo-terminals,
calibrated the way a user calibrates) run the shipped bundle on `handover_pen` (the task that moves both arms), the
cameras replayed from a recorded sim episode. From rest both hands stand above the safety layer's workspace box; before the approach every chunk was
rejected and only the grippers moved. What the virtual motors were commanded to, read in their own units, must
stay inside the URDF's limits throughout."""

import json
import re
import threading

import numpy as np
import pytest
from typer.testing import CliRunner

from firmware_bridge.motor_table import MotorTable
from firmware_bridge.rehearsal.operator import true_zero_error
from kinrt_edge.cli import app
from kinrt_edge.core.joints import ARM_INDICES, CAMERA_NAMES, JOINT_NAMES
from kinrt_edge.robot import can_robot
from kinrt_edge.robot.calibration_store import robot_table_path
from kinrt_edge.safety.robot_model import load_robot_model
from kinrt_edge.sim.collect import collect

runner = CliRunner()
STEPS = 120
TASK = "handover_pen"


@pytest.fixture(scope="module")
def replayed_cameras(tmp_path_factory):
    """`--camera NAME=video.mp4` for each view: one recorded sim episode of the task (LeRobot's layout)."""
    root = tmp_path_factory.mktemp("recording") / TASK
    collect(root, [TASK], 1, image_size=64, dataset_format="lerobot")
    args = []
    for name in CAMERA_NAMES:
        (video,) = (root / "videos" / f"observation.images.{name}").rglob("*.mp4")
        args += ["--camera", f"{name}={video}"]
    return args


class TruePositions:
    """Samples every virtual joint's true position (its motor's own reading, less what the table does not know)
    while the run goes on: the robot is the one `run` opens, watched, not replaced."""

    def __init__(self, monkeypatch, table: MotorTable):
        self.table, self.samples, self._stop = table, [], threading.Event()
        real_open = can_robot.CanRobot.open.__func__

        def open_and_watch(cls, *args, **kwargs):
            robot = real_open(cls, *args, **kwargs)
            self._thread = threading.Thread(target=self._watch, args=(robot.firmware,), daemon=True)
            self._thread.start()
            return robot

        monkeypatch.setattr(can_robot.CanRobot, "open", classmethod(open_and_watch))

    def _watch(self, firmware) -> None:
        joints = [m for m in self.table.motors if m.role == "joint"]
        offset = {m.joint: (true_zero_error(m.motor_id) if self.table.calibration_required else 0.0) for m in joints}
        while not self._stop.wait(0.01):
            self.samples.append({m.joint: (shaft(firmware.motor(m.joint)) - offset[m.joint] - m.zero_offset) / m.scale for m in joints})

    def array(self) -> np.ndarray:
        self._stop.set()
        self._thread.join()
        return np.array([[s[name] for name in JOINT_NAMES] for s in self.samples])


def shaft(motor) -> float:
    """A virtual motor's shaft angle in its own frame (motor rad): a RobStride O3's ``position``, a Damiao's ``p``."""
    return motor.position if hasattr(motor, "position") else motor.p


@pytest.mark.parametrize("table_name", ["motors", "diyrobot"])
def test_from_rest_the_arms_reach_the_start_pose_and_follow_the_policy(
    table_name, replayed_cameras, diyrobot_calibration, tmp_path, monkeypatch
):
    table_path = robot_table_path("diyrobot", None) if table_name == "diyrobot" else None  # None: the shipped Damiao table
    table = MotorTable.default() if table_path is None else MotorTable.load(table_path)
    truth = TruePositions(monkeypatch, table)
    out = tmp_path / "runs"
    motors = [] if table_path is None else ["--motors", str(table_path), "--calibration", diyrobot_calibration.source]
    args = ["run", "--robot", "virtual", *motors, "--task", TASK]
    result = runner.invoke(app, [*args, "--max-steps", str(STEPS), *replayed_cameras, "--out", str(out)])
    assert result.exit_code == 0, result.output
    true_q = truth.array()

    summary = json.loads((out / "robot_episode0.json").read_text())
    approach = summary["approach"]
    assert approach["to"].startswith("start pose") and approach["reached_error"] <= 0.02
    assert approach["peak_speed_share"] <= 0.5
    assert summary["steps"] == STEPS and summary["stopped_by"] is None
    assert summary["rejected_chunks"] <= summary["chunks"] / 4, summary

    trace = np.load(out / "robot_episode0.npz")
    assert list(trace["joint_names"]) == list(JOINT_NAMES)
    rest = np.zeros(len(JOINT_NAMES))
    np.testing.assert_allclose(trace["approach_measured"][0], rest, atol=0.02)  # it started at rest
    # The policy moves every arm joint (not only the grippers): each one's setpoint travels during the episode.
    # (A frozen arm's is exactly 0; the wrist pitches, joint4, barely move in the demonstrations either.)
    travel = np.ptp(trace["targets"], axis=0)[list(ARM_INDICES)]
    assert np.all(travel > 1e-4) and np.sum(travel > 0.1) >= 8, dict(zip(np.array(JOINT_NAMES)[list(ARM_INDICES)], travel.round(4)))

    urdf = load_robot_model()
    assert len(true_q) > 100
    outside = (true_q < urdf.lower - 0.01) | (true_q > urdf.upper + 0.01)  # 0.01: what a position loop overshoots
    assert not outside.any(), [JOINT_NAMES[j] for j in np.flatnonzero(outside.any(axis=0))]

    run_summary = json.loads((out / "summary.json").read_text())
    assert run_summary["return"]["to"] == "rest pose" and run_summary["bridge"]["shutdown"]["parked"]


def test_dry_run_prints_the_planned_approach_and_moves_nothing(tmp_path):
    result = runner.invoke(
        app, ["run", "--robot", "virtual", "--dry-run", "--task", "pick_box", "--max-steps", "5", "--out", str(tmp_path)]
    )
    assert result.exit_code == 0, result.output
    text = result.output
    assert (
        "approach to the start pose (URDF home: the bundle records none)" in text
        and re.search(r"left_joint3: [+-]0\.0\d\d -> \+1\.900, peak 1\.50/s \(50% of the URDF's\)", text)
        and "of the URDF's" in text
    )
    summary = json.loads((tmp_path / "robot_episode0.json").read_text())
    assert "reached_error" not in summary["approach"] and summary["approach"]["steps"] > 10


def test_a_start_pose_outside_the_limits_is_refused_before_anything_opens(tmp_path):
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps({name: (5.0 if name == "left_joint2" else 0.0) for name in JOINT_NAMES}))
    result = runner.invoke(app, ["run", "--robot", "virtual", "--start-pose", str(pose), "--task", "pick_box", "--out", str(tmp_path)])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "left_joint2 at 5.0000, outside its limits" in result.output.replace("\n", "") and "opening" not in result.output
