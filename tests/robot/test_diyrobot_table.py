"""The real DIYRobot's motor table (firmware_bridge/diyrobot.toml): 14 RobStride O3 on two AT adapters.

It must load, fit the URDF, and drive the closed loop against virtual RobStride motors
(`run --robot virtual --motors firmware_bridge/diyrobot.toml`), each arm over the AT framing on a pty cable.
"""

import json
from importlib import resources

import numpy as np
import pytest
from typer.testing import CliRunner

from firmware_bridge.motor_table import MotorTable
from firmware_bridge.rehearsal.operator import true_zero_error
from firmware_bridge.robstride.frames import MotorMode
from kinrt_edge.cli import app
from kinrt_edge.core.joints import CAMERA_NAMES, JOINT_NAMES
from kinrt_edge.robot import CanRobot
from kinrt_edge.robot.motor_limits import check_motor_table, load_motor_table

TABLE = resources.files("firmware_bridge").joinpath("diyrobot.toml")
runner = CliRunner()


def test_the_diyrobot_table_loads_and_fits_the_urdf():
    table = MotorTable.load(TABLE)
    assert check_motor_table(table) is table and load_motor_table(TABLE).joints == JOINT_NAMES
    assert {c.name: (c.interface, c.device) for c in table.channels} == {
        "left": ("robstride_at", "/dev/diyrobot/follower-left"),
        "right": ("robstride_at", "/dev/diyrobot/follower-right"),
    }
    assert [m.motor_id for m in table.motors] == [*range(1, 8), *range(11, 18)]
    assert {m.family for m in table.motors} == {"robstride"} and {m.model for m in table.motors} == {"O3"}
    assert [m.channel for m in table.motors] == ["left"] * 7 + ["right"] * 7
    for side in ("left", "right"):
        gains = {
            j: (table.motor(f"{side}_{j}").kp, table.motor(f"{side}_{j}").kd) for j in ("joint1", "joint2", "joint3", "joint4", "gripper")
        }
        assert gains == {
            "joint1": (120.0, 3.0),
            "joint2": (120.0, 3.0),
            "joint3": (160.0, 2.4),
            "joint4": (18.0, 0.8),
            "gripper": (15.0, 0.8),
        }
        gripper = table.motor(f"{side}_gripper")
        assert gripper.scale == 50.0 and gripper.to_motor(0.04) == pytest.approx(2.0)  # the assumed rotary mapping
    for m in table.motors:  # motor-side protections: chosen, and below the O3's mapping maxima
        limits = dict(m.motor_limits)
        assert m.max_velocity * m.scale < limits["limit_spd"] < m.ranges.vmax and limits["limit_torque"] < m.ranges.tmax


def test_virtual_robstride_robot_moves_parks_and_disables(diyrobot_calibration):
    robot = CanRobot.open("virtual", motors=TABLE, control_hz=50.0, image_size=32, calibration=diyrobot_calibration)
    try:
        q0 = robot.read_state()
        np.testing.assert_allclose(q0, [m.rest for m in robot.bus.motors], atol=1e-3)
        target = q0.copy()
        target[3], target[13] = 0.3, 0.03  # left_joint4, right_gripper (0.03 m = 1.5 motor rad)
        for k in range(1, 41):
            robot.send_targets(q0 + (target - q0) * min(1.0, k / 20))
        assert robot.read_state()[3] == pytest.approx(0.3, abs=0.05) and robot.read_state()[13] == pytest.approx(0.03, abs=0.003)
        # motor rad on the virtual O3, whose true zero the calibration found
        assert robot.firmware.motor("right_gripper").position == pytest.approx(1.5 + true_zero_error(17), abs=0.15)
    finally:
        robot.close()
    summary = robot.summary()
    assert summary["shutdown"]["parked"] and summary["shutdown"]["done"] and summary["trip"] is None
    # Each arm keeps its robstride_at interface, on a pty cable to its virtual motors (firmware_bridge.rehearsal.robot).
    assert set(summary["channels"]) == {"left", "right"} and {c["interface"] for c in summary["channels"].values()} == {"robstride_at"}
    assert set(robot.firmware.modes().values()) == {MotorMode.RESET}  # every motor ends disabled


def test_a_short_episode_on_virtual_robstride_motors(tiny_bundle, tmp_path, diyrobot_calibration):
    out = tmp_path / "runs"
    args = ["--robot", "virtual", "--motors", TABLE, "--calibration", diyrobot_calibration.source, "--bundle", tiny_bundle]
    args += ["--prompt", "press the button"]
    result = runner.invoke(
        app, ["run", *map(str, args), "--max-steps", "20", "--actions-per-chunk", "10", "--threads", "1", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "robot_episode0.json").read_text())
    assert summary["steps"] == 20 and summary["chunks"] == 2 and summary["latency_ms"]["infer"]["p50"] > 0
    bridge = summary["bridge"]
    assert bridge["trip"] is None and bridge["cycles"] >= 20 and bridge["frames_sent"] >= 20 * 14
    assert set(bridge["channels"]) == {"left", "right"}
    assert set(bridge["camera_frames"]) == set(CAMERA_NAMES)
    shutdown = json.loads((out / "summary.json").read_text())["bridge"]["shutdown"]
    assert shutdown["parked"] and shutdown["done"] and shutdown["unanswered"] == []  # every motor answered its disable
    assert "parked and disabled" in result.output


def test_channel_option_replaces_a_device_and_refuses_unknown_names(tiny_bundle, tmp_path, diyrobot_calibration):
    synthetic = [arg for name in CAMERA_NAMES for arg in ("--camera", f"{name}=synthetic")]
    base = ["run", "--robot", "diyrobot", "--motors", str(TABLE), "--calibration", diyrobot_calibration.source, *synthetic]
    base += ["--bundle", str(tiny_bundle), "--prompt", "x"]
    result = runner.invoke(app, [*base, "--channel", "middle=/dev/ttyUSB0", "--out", str(tmp_path)])
    assert result.exit_code == 1 and "no channel 'middle'" in result.output and "channels: left, right" in result.output
    result = runner.invoke(app, [*base, "--channel", "left", "--out", str(tmp_path)])
    assert result.exit_code == 1 and "--channel takes NAME=DEVICE" in result.output
    # The override reaches the bus: the left arm is opened on the given device (absent here, so it fails safe).
    result = runner.invoke(app, [*base, "--channel", "left=/dev/kinrt-no-such-adapter", "--out", str(tmp_path)])
    assert result.exit_code == 1 and "cannot open CAN channel 'left' (/dev/kinrt-no-such-adapter)" in result.output
    assert "Traceback" not in result.output
