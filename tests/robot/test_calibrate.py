"""`kinrt-edge calibrate` end to end on the virtual DIYRobot, whose true motor zeros are not its table's placeholders,
and `run` refusing to enable the robot without a calibration."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from typer.testing import CliRunner

from firmware_bridge.bus import MotorBus
from firmware_bridge.calibration import Calibration
from firmware_bridge.errors import CalibrationError
from firmware_bridge.motor_table import MotorTable
from firmware_bridge.rehearsal.operator import true_zero_error
from kinrt_edge.cli import app
from kinrt_edge.robot import CanRobot
from kinrt_edge.robot.calibrate import CalibrateOptions, record_rest, run_calibration
from kinrt_edge.robot.calibration_store import robot_table_path
from kinrt_edge.robot.can_robot import start_virtual_robot

TABLE_PATH = robot_table_path("diyrobot", None)
TABLE = MotorTable.load(TABLE_PATH)
runner = CliRunner()
FAST = ["--seconds", "1", "--rest-seconds", "0.2", "--yes"]


def true_joint_positions(robot: CanRobot) -> np.ndarray:
    """Where the virtual joints physically are: their motors' positions less the true zeros the table does not know."""
    return np.array(
        [(robot.firmware.motor(m.joint).position - true_zero_error(m.motor_id) - m.zero_offset) / m.scale for m in TABLE.motors]
    )


def test_calibrate_then_run_on_the_virtual_robot(tiny_bundle, tmp_path, calibration_dir):
    # No -o: the calibration goes to the table's default place, where run finds it.
    result = runner.invoke(app, ["calibrate", "--robot", "virtual", "--motors", str(TABLE_PATH), *FAST])
    assert result.exit_code == 0, result.output
    path = calibration_dir / "diyrobot.toml"
    calibration = Calibration.read(path)
    assert "move every joint by hand" in result.output.lower() and f"wrote {path}" in result.output.replace("\n", "")
    for j, m in zip(calibration.joints, TABLE.motors):
        assert j.motor_id == m.motor_id and m.lower <= j.lower < j.upper <= m.upper  # the table stays the outer bound
        if not m.joint.endswith("gripper"):  # the true zeros were found
            assert j.zero_offset == pytest.approx(m.zero_offset + true_zero_error(m.motor_id), abs=2e-3)
        else:
            assert j.scale == pytest.approx(m.scale, rel=0.02) and j.zero_offset == pytest.approx(true_zero_error(m.motor_id), abs=0.02)

    out = tmp_path / "runs"
    args = ["--robot", "virtual", "--motors", TABLE_PATH, "--bundle", tiny_bundle, "--prompt", "press the button", "--threads", "1"]
    result = runner.invoke(app, ["run", *map(str, args), "--max-steps", "10", "--actions-per-chunk", "10", "--out", str(out)])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["calibration"] == str(path) and summary["bridge"]["shutdown"]["parked"] and "warnings" not in summary

    # Calibrated, the robot reads where its joints truly are; the table's placeholders read them 0.15-0.45 rad off.
    robot = CanRobot.open("virtual", motors=TABLE, control_hz=50.0, image_size=32, calibration=calibration)
    try:
        np.testing.assert_allclose(robot.read_state(), true_joint_positions(robot), atol=2e-3)
        assert robot.bus.table.calibration == str(path)
    finally:
        robot.close()


def test_run_refuses_to_enable_without_calibration_before_loading_the_policy(tmp_path, calibration_dir):
    missing_bundle = tmp_path / "no-bundle"  # never reached: the calibration is checked first
    args = ["run", "--robot", "virtual", "--motors", str(TABLE_PATH), "--bundle", str(missing_bundle), "--prompt", "x"]
    result = runner.invoke(app, [*args, "--out", str(tmp_path / "runs")])
    assert result.exit_code == 1 and "Traceback" not in result.output
    text = result.output.replace("\n", "")
    assert "needs a calibration before its motors may be enabled" in text and str(calibration_dir / "diyrobot.toml") in text
    assert "kinrt-edge calibrate --robot virtual --motors" in text and "--calibration" in text
    # The real robot's default table and calibration place: the same refusal, nothing opened.
    result = runner.invoke(app, ["run", "--robot", "diyrobot", "--bundle", str(missing_bundle), "--prompt", "x", "--out", str(tmp_path)])
    assert result.exit_code == 1 and "kinrt-edge calibrate --robot diyrobot -o" in result.output.replace("\n", "")
    # A named calibration file that is not there is refused, never skipped.
    result = runner.invoke(app, [*args, "--calibration", str(tmp_path / "nope.toml"), "--out", str(tmp_path)])
    assert result.exit_code == 1 and "cannot read calibration" in result.output


def test_the_bus_itself_refuses_to_enable_the_uncalibrated_virtual_robot():
    with pytest.raises(Exception, match="needs a calibration before its motors may be enabled") as err:
        CanRobot.open("virtual", motors=TABLE, control_hz=50.0, image_size=32)
    assert type(err.value).__name__ == "MotorSetupError"


def test_a_dry_run_without_calibration_enables_nothing_and_says_so(tiny_bundle, tmp_path):
    out = tmp_path / "runs"
    args = ["--robot", "virtual", "--motors", TABLE_PATH, "--dry-run", "--bundle", tiny_bundle, "--prompt", "x", "--threads", "1"]
    result = runner.invoke(app, ["run", *map(str, args), "--max-steps", "5", "--actions-per-chunk", "5", "--out", str(out)])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["bridge"]["dry_run"] and summary["calibration"] is None
    assert "not calibrated" in summary["warnings"][0] and "not calibrated" in result.output


def test_a_robot_moved_during_the_rest_step_is_refused():
    robot = start_virtual_robot(TABLE)
    bus = MotorBus(robot.table, robot.channel, interface="virtual", period_s=0.02, reply_timeout_s=0.25)
    arm = robot  # the virtual robot moves a disabled joint by hand
    stop = threading.Event()

    def nudge():  # a hand still on the shoulder: 3 degrees over the rest step
        start = arm.motor("left_joint2").position
        for k in range(30):
            if stop.wait(0.01):
                return
            arm.back_drive("left_joint2", start + np.radians(3) * k / 29)

    try:
        bus.open()
        hand = threading.Thread(target=nudge)
        hand.start()
        with pytest.raises(CalibrationError, match=r"^the recording: left_joint2.measured_rest: moved \d\.\d degrees while the robot"):
            record_rest(bus, TABLE, 0.4)
    finally:
        stop.set()
        hand.join()
        bus.close()
        robot.stop()


def test_ctrl_c_or_a_refusal_writes_no_file(tmp_path):
    path = tmp_path / "cal.toml"

    def ctrl_c_at_the_second_step(message):
        if "move the joints" in message:
            raise KeyboardInterrupt

    options = CalibrateOptions("virtual", motors=TABLE_PATH, seconds=1.0, rest_seconds=0.1, output=path, prompt=ctrl_c_at_the_second_step)
    with pytest.raises(KeyboardInterrupt):
        run_calibration(options)
    assert not path.exists()
    # No sweep at all (one reading, at rest): refused, naming the first joint; nothing is written.
    options = CalibrateOptions("virtual", motors=TABLE_PATH, seconds=1e-3, rest_seconds=0.1, output=path)
    with pytest.raises(CalibrationError, match="left_joint1.measured_max: the joint was never seen moving"):
        run_calibration(options)
    assert not path.exists() and list(tmp_path.iterdir()) == []
    result = runner.invoke(app, ["calibrate", "--robot", "virtual", "-o", str(tmp_path / "cal.json"), *FAST])
    assert result.exit_code == 1 and "ending in .toml" in result.output
    # The Damiao demo table's virtual motors have no virtual hand: one clear line, everything closed again.
    result = runner.invoke(app, ["calibrate", "--robot", "virtual", "-o", str(path), *FAST])
    assert result.exit_code == 1 and "moves only RobStride motors by hand" in result.output and not path.exists()


def test_a_shipped_table_is_named_by_diyrobot_and_its_calibration_is_found_by_default(calibration_dir, diyrobot_calibration):
    from kinrt_edge.robot.calibration_store import default_calibration_path, resolve_calibration

    table = MotorTable.load(TABLE_PATH)
    assert default_calibration_path(table) == calibration_dir / "diyrobot.toml"
    assert resolve_calibration(table, "diyrobot", None, dry_run=True) is None  # a dry run may go without
    assert resolve_calibration(MotorTable.default(), "can0", None, dry_run=False) is None  # the Damiao table needs none
    diyrobot_calibration.write(calibration_dir / "diyrobot.toml")
    assert resolve_calibration(table, "diyrobot", None, dry_run=False).joints == diyrobot_calibration.joints
