"""`run --robot virtual` on the DIYRobot's table goes through the AT framing (real bytes through pty cables), and a
CanRobot with the Damiao base and lift held (diyrobot.toml's chassis block) keeps them still, trips on their faults,
and on an unplugged arm adapter.
"""

from __future__ import annotations

import json
import re
from importlib import resources

import numpy as np
import pytest
from typer.testing import CliRunner

from firmware_bridge.damiao.frames import MotorState
from firmware_bridge.errors import SafeStateError
from firmware_bridge.motor_table import MotorTable
from firmware_bridge.robstride.at_adapter import RobStrideATBus
from firmware_bridge.robstride.frames import MotorMode
from kinrt_edge.cli import app
from kinrt_edge.core.errors import RobotMismatchError
from kinrt_edge.core.joints import JOINT_NAMES
from kinrt_edge.robot import CanRobot
from kinrt_edge.robot.motor_limits import load_motor_table

HELD = ("base_left_wheel", "base_back_wheel", "base_right_wheel", "lift")


def diyrobot_text(with_chassis: bool) -> str:
    """The shipped table without its calibration requirement (the virtual motors' zeros are the table's); with the
    chassis block the file ships commented out, uncommented."""
    text = resources.files("firmware_bridge").joinpath("diyrobot.toml").read_text()
    text = re.sub(r"(?m)^\[calibration\]\n(?:\w+ *=.*\n)*", "", text)
    if with_chassis:
        text += re.sub(r"(?m)^# ?", "", re.search(r"(?ms)^# BEGIN chassis\n(.*?)^# END chassis\n", text).group(1))
    return text


def open_mixed(**options) -> CanRobot:
    table = MotorTable.from_toml(diyrobot_text(with_chassis=True), source="diyrobot.toml + chassis")
    return CanRobot.open("virtual", motors=table, image_size=32, **options)


def test_run_virtual_on_the_diyrobot_table_crosses_the_at_framing(tiny_bundle, tmp_path):
    table = tmp_path / "diyrobot.toml"
    table.write_text(diyrobot_text(with_chassis=False))
    out = tmp_path / "runs"
    args = ["run", "--robot", "virtual", "--motors", str(table), "--bundle", str(tiny_bundle), "--prompt", "press the button"]
    result = CliRunner().invoke(app, [*args, "--max-steps", "10", "--actions-per-chunk", "10", "--threads", "1", "--out", str(out)])
    assert result.exit_code == 0, result.output
    bridge = json.loads((out / "robot_episode0.json").read_text())["bridge"]
    assert bridge["trip"] is None and bridge["cycles"] >= 10 and bridge["frames_sent"] >= 10 * 14
    # Both arms were driven through the robstride_at interface on a pseudo-terminal, as on the robot's CH340 adapters.
    assert {ch: c["interface"] for ch, c in bridge["channels"].items()} == {"left": "robstride_at", "right": "robstride_at"}
    assert all(c["device"].startswith("/dev/pts/") for c in bridge["channels"].values())
    shutdown = json.loads((out / "summary.json").read_text())["bridge"]["shutdown"]
    assert shutdown["parked"] and shutdown["done"] and shutdown["unanswered"] == []


def test_held_base_and_lift_stay_still_while_the_policy_drives_its_14_joints():
    robot = open_mixed(control_hz=20.0)
    try:
        assert robot.bus.joints[14:] == HELD and robot.bus.joints[:14] == JOINT_NAMES
        q0 = robot.read_state()
        assert q0.shape == (14,)  # the policy's state never includes the held motors
        lift0 = robot.firmware.positions()["lift"]
        target = q0.copy()
        target[3] = 0.2  # left_joint4
        for k in range(1, 16):
            robot.send_targets(q0 + (target - q0) * min(1.0, k / 6))
            assert abs(robot.firmware.positions()["lift"] - lift0) < 1e-3
        assert robot.read_state()[3] == pytest.approx(0.2, abs=0.05)
        for wheel in HELD[:3]:
            cmd = robot.firmware.motor(wheel).cmd
            assert cmd.kp == 0.0 and abs(cmd.velocity) < 0.02  # zero speed, no spring
        assert robot.firmware.motor("lift").cmd.kp == pytest.approx(20.0, abs=0.2)
        assert not robot.limited  # the robot fills the held setpoints in: nothing to override
        for ch in ("left", "right"):
            at = robot.bus.can_buses[ch]
            assert isinstance(at, RobStrideATBus) and at.parser.frames >= 15 * 7  # replies parsed from AT bytes
            assert min(robot.firmware.cables[ch].bytes_carried) >= 17 * 7 * 15
    finally:
        robot.close()
    summary = robot.summary()
    assert summary["shutdown"]["parked"] and summary["shutdown"]["done"] and summary["trip"] is None
    assert summary["channels"]["chassis"]["interface"] == "virtual"  # never the real /dev/diyrobot/chassis
    assert set(robot.firmware.states().values()) == {MotorState.DISABLED} and set(robot.firmware.modes().values()) == {MotorMode.RESET}


def test_a_fault_on_the_held_lift_trips_the_robot_within_two_periods():
    robot = open_mixed(control_hz=20.0)
    try:
        robot.send_targets(robot.read_state())
        k = robot.bus.cycle
        robot.firmware.inject_fault("lift", MotorState.OVERCURRENT)
        with pytest.raises(SafeStateError, match=r"lift .*OVERCURRENT"):
            for _ in range(10):
                robot.send_targets(robot.read_state())
        assert robot.bus.trip.joint == "lift" and robot.bus.trip.cycle - k <= 2
    finally:
        robot.close()
    assert robot.summary()["shutdown"]["damped"] and "lift" in robot.summary()["trip"]
    assert robot.firmware.disabled()


def test_an_unplugged_arm_adapter_trips_the_robot_and_is_reported():
    robot = open_mixed(control_hz=20.0)
    try:
        robot.send_targets(robot.read_state())
        robot.firmware.cables["right"].close()  # the right arm's adapter is pulled out mid-run
        with pytest.raises(SafeStateError, match="right"):
            for _ in range(10):
                robot.send_targets(robot.read_state())
    finally:
        robot.close()
    summary = robot.summary()
    assert "right" in summary["trip"] and summary["shutdown"]["damped"] and not summary["shutdown"]["done"]
    assert set(summary["shutdown"]["unanswered"]) == set(JOINT_NAMES[7:])  # reported: their stop was never confirmed
    modes = robot.firmware.modes()
    assert set(robot.firmware.states().values()) == {MotorState.DISABLED} and {modes[j] for j in JOINT_NAMES[:7]} == {MotorMode.RESET}


def test_only_the_policy_joints_must_be_the_14_and_fit_the_urdf():
    text = diyrobot_text(with_chassis=True)
    table = load_motor_table(MotorTable.from_toml(text, source="mixed.toml"))  # held motors: not in the URDF, accepted
    assert table.policy_joints == JOINT_NAMES and len(table.motors) == 18
    demoted = text.replace('joint = "right_gripper"', 'joint = "right_gripper"\nrole = "held"')
    with pytest.raises(RobotMismatchError, match=r"mixed.toml drives .*right_joint6'\] \(role \"joint\"\); the policy's joint order"):
        load_motor_table(MotorTable.from_toml(demoted, source="mixed.toml"))
    promoted = text.replace('joint = "lift"\nrole = "held"', 'joint = "lift"\nrole = "joint"')
    with pytest.raises(RobotMismatchError, match=r"'lift'\] \(role \"joint\"\)"):
        load_motor_table(MotorTable.from_toml(promoted, source="mixed.toml"))


def test_send_targets_maps_the_14_policy_joints_onto_the_full_motor_list():
    robot = open_mixed(control_hz=20.0)
    try:
        q0 = robot.read_state()
        robot.send_targets(q0)
        sent = robot.bus.setpoints
        assert sent.shape == (18,)
        np.testing.assert_allclose(sent[:14], q0, atol=1e-9)
    finally:
        robot.close()
