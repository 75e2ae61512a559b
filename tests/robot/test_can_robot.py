"""CanRobot on the in-process virtual DIYRobot: the executor's Robot interface over the real bridge."""

import time
from pathlib import Path

import numpy as np
import pytest

from firmware_bridge.damiao.frames import MotorState
from firmware_bridge.errors import BridgeError, SafeStateError
from kinrt_edge.core.errors import RobotMismatchError
from kinrt_edge.core.joints import CAMERA_NAMES, JOINT_NAMES
from kinrt_edge.robot import CanRobot


def open_virtual(**options):
    return CanRobot.open("virtual", control_hz=50.0, image_size=32, **options)


def test_virtual_robot_moves_and_parks():
    robot = open_virtual()
    try:
        q0 = robot.read_state()
        assert q0.shape == (len(JOINT_NAMES),)
        np.testing.assert_allclose(q0, [m.rest for m in robot.bus.motors], atol=1e-3)
        images = robot.read_images()
        assert set(images) == set(CAMERA_NAMES) and images["base_0_rgb"].shape == (32, 32, 3)
        target = q0.copy()
        target[3] = 0.3  # left_joint4
        for k in range(1, 41):
            robot.send_targets(q0 + (target - q0) * min(1.0, k / 20))
        assert robot.read_state()[3] == pytest.approx(0.3, abs=0.05)
        with pytest.raises(RobotMismatchError, match=r"shape \(14,\)"):
            robot.send_targets(np.zeros(6))
    finally:
        robot.close()
    summary = robot.summary()
    assert summary["shutdown"]["parked"] and summary["shutdown"]["done"] and summary["trip"] is None
    assert summary["frames_sent"] > 40 * 14 and summary["camera_refused_stale"] == dict.fromkeys(CAMERA_NAMES, 0)
    assert set(robot.firmware.states().values()) == {MotorState.DISABLED}
    with pytest.raises(BridgeError, match="closed"):
        robot.read_state()


def test_fault_surfaces_as_safe_state_error():
    robot = open_virtual()
    try:
        robot.firmware.inject_fault("right_joint3", MotorState.OVERCURRENT)
        with pytest.raises(SafeStateError, match=r"right_joint3 .*OVERCURRENT"):
            for _ in range(10):
                robot.send_targets(robot.read_state())
    finally:
        robot.close()
    assert robot.summary()["shutdown"]["damped"]


def test_a_loop_that_stops_sending_gets_the_robot_parked():
    robot = open_virtual(max_hold_s=0.3)
    try:
        robot.send_targets(robot.read_state())
        time.sleep(1.0)  # the policy loop "hangs"
        with pytest.raises(BridgeError, match="no target from the control loop"):
            robot.send_targets(robot.read_state())
        assert robot.bus.report.parked
    finally:
        robot.close()


def test_dry_run_never_enables():
    robot = open_virtual(dry_run=True)
    try:
        q0 = robot.read_state()
        for _ in range(5):
            robot.send_targets(q0 + 0.2)
        assert robot.bus.dry_run_frames  # commands computed and logged
    finally:
        robot.close()
    assert set(robot.firmware.states().values()) == {MotorState.DISABLED}
    assert robot.summary()["dry_run"]


def test_table_with_other_joints_is_refused(tmp_path):
    text = (Path(__file__).resolve().parents[2] / "firmware_bridge" / "motors.toml").read_text()
    path = tmp_path / "motors.toml"
    path.write_text(text.replace('joint = "left_joint1"', 'joint = "left_shoulder"'))
    with pytest.raises(RobotMismatchError, match="left_shoulder"):
        CanRobot.open("virtual", motors=path)


def test_bridge_limits_back_up_the_safety_layer_without_cutting_it():
    from firmware_bridge.motor_table import MotorTable
    from kinrt_edge.safety import SafetyLayer

    motors = MotorTable.default().motors
    lower, upper = np.array([m.lower for m in motors]), np.array([m.upper for m in motors])
    velocity = np.array([m.max_velocity for m in motors])
    safety = SafetyLayer(20.0)
    assert np.all(lower <= safety.lower) and np.all(upper >= safety.upper)  # every position it lets through
    assert np.all(velocity * safety.dt >= safety.max_step - 1e-12)  # every step it lets through
