"""The bridge against each family's virtual motors: start-up, enable without a jump, limits, shutdown, e-stop, dry run.

Every test runs for Damiao and for RobStride (the ``family`` fixture); ``test_damiao_*`` / ``test_robstride_*`` are one family's own."""

from __future__ import annotations

import time

import numpy as np
import pytest

from firmware_bridge.bus import Phase
from firmware_bridge.damiao.frames import TIMEOUT_UNIT_S, ControlMode, Register
from firmware_bridge.errors import BridgeError, MotorSetupError, MotorSilentError, SafeStateError
from firmware_bridge.robstride import frames as rs

# Inside every soft limit; the gravity-loaded joints 2 and 3 hang (0) because a disabled virtual arm sinks, like a real one.
START = [0.4, 0.0, 0.0, -0.5, 0.2, 1.0, 0.02, -0.4, 0.0, 0.0, 0.5, -0.3, -1.0, 0.03]


@pytest.mark.parametrize("family", ["damiao"], indirect=True)
def test_damiao_open_sets_timeout_and_mit_mode(rig):
    with rig() as r:
        r.firmware.motor("left_joint3").registers[Register.CTRL_MODE] = ControlMode.POS_VEL
        r.bus.open()
        units = round(r.table.motor_timeout_ms * 1e-3 / TIMEOUT_UNIT_S)
        for joint, motor in r.firmware.motors.items():
            assert motor.registers[Register.TIMEOUT] == units, joint
            assert motor.registers[Register.CTRL_MODE] == ControlMode.MIT, joint
        assert r.bus.phase is Phase.OPEN


@pytest.mark.parametrize("family", ["robstride"], indirect=True)
def test_robstride_open_sets_motion_mode_timeout_and_the_motor_side_limits(rig):
    with rig() as r:
        r.firmware.motor("left_joint3").params[rs.Param.RUN_MODE] = rs.RunMode.VELOCITY
        r.bus.open()
        counts = round(r.table.motor_timeout_ms * 1e-3 * rs.CAN_TIMEOUT_COUNTS_PER_S)
        for joint, motor in r.firmware.motors.items():
            assert motor.params[rs.Param.RUN_MODE] == rs.RunMode.MOTION, joint
            assert motor.params[rs.Param.CAN_TIMEOUT] == counts, joint
            assert motor.params[rs.Param.LIMIT_TORQUE] == pytest.approx(17.0), joint
        assert r.bus.phase is Phase.OPEN


def test_enable_ramps_from_the_measured_pose_without_a_jump(rig):
    with rig(positions=START) as r:
        r.bus.open()
        state = r.bus.enable()
        np.testing.assert_allclose(state.positions, START, atol=0.03)
        order = [c for c in r.log.commands() if c[1] != "OTHER"]  # start-up parameters aside
        first_enable = order.index(next(c for c in order if c[1] == "ENABLE"))
        assert {c[1] for c in order[:first_enable]} == {"CLEAR"}  # errors cleared before any enable
        q = r.family.quantum
        for m in r.table.motors:
            frames = [cmd for joint, cmd in r.log.mit_frames() if joint == m.joint]
            assert frames[0].kp == 0.0 and frames[0].kd == pytest.approx(m.kd, abs=q(m, "kd"))  # kp = 0, damped
            ramp = frames[1:]
            held = m.to_joint(ramp[0].position)  # the pose measured in reply to the kp = 0 frame
            assert held == pytest.approx(m.to_joint(frames[0].position), abs=0.01)
            assert held == pytest.approx(START[r.table.joints.index(m.joint)], abs=0.03)
            eps = q(m, "q") / m.scale
            for f in ramp:  # every ramp frame holds that pose: no setpoint jump at all
                assert f.kp > 0 and abs(m.to_joint(f.position) - held) <= 2 * eps
            gains = [f.kp for f in frames]
            assert gains == sorted(gains) and gains[-1] == pytest.approx(m.kp, abs=q(m, "kp"))
        np.testing.assert_allclose(
            r.bus.setpoints,
            [m.to_joint(f.position) for m in r.table.motors for j, f in r.log.mit_frames()[-14:] if j == m.joint],
            atol=1e-3,
        )


def test_silent_motor_at_enable_refuses_to_start_naming_it(rig):
    with rig() as r:
        r.bus.open()
        r.firmware.silence("right_joint5")
        with pytest.raises(MotorSilentError, match=r"right_joint5 \(id 0x0C on bridge-test-\d+\)") as err:
            r.bus.enable()
        assert err.value.joints == ("right_joint5",)
        assert "ENABLE" not in {c for _, c in r.log.commands()}  # nothing was enabled
        assert r.bus.phase is Phase.OFF


def test_silent_motor_at_open_refuses_to_start(rig):
    with rig() as r:
        r.firmware.silence("left_gripper")
        r.firmware.silence("left_joint1")
        with pytest.raises(MotorSilentError, match=r"left_joint1 .*left_gripper .*check power, CAN wiring") as err:
            r.bus.open()
        assert err.value.joints == ("left_joint1", "left_gripper")
        assert r.bus.can_buses == {}  # closed again


@pytest.mark.parametrize("family", ["damiao"], indirect=True)
def test_damiao_wrong_mapping_register_refuses_to_start(rig):
    with rig() as r:
        r.firmware.motor("left_joint2").registers[Register.VMAX] = 30.0  # a DM4310's range on a DM4340 entry
        with pytest.raises(MotorSetupError, match=r"left_joint2 .*VMAX register reads 30 but the table's DM4340 maps \+-10"):
            r.bus.open()


def test_joint_outside_soft_limits_refuses_to_enable(rig):
    start = list(START)
    start[3] = -2.05  # left_joint4 beyond its soft limit -1.99, inside the hard stop
    with rig(positions=start) as r:
        r.bus.open()
        with pytest.raises(MotorSetupError, match=r"left_joint4 .* at -2\.05\d \(soft limits \[-1.99, 1.99\]\)"):
            r.bus.enable()
        assert "ENABLE" not in {c for _, c in r.log.commands()}


def test_command_tracks_within_the_rate_limit(rig):
    with rig(positions=START) as r:
        r.bus.open()
        r.bus.enable()
        target = np.array(START) + np.array([0.3] * 6 + [0.01] + [-0.3] * 6 + [-0.01])
        previous = r.bus.setpoints.copy()
        max_step = np.array([m.max_velocity for m in r.table.motors]) * r.bus.period_s
        for _ in range(40):
            result = r.bus.command(target)
            assert np.all(np.abs(result.sent - previous) <= max_step * (1 + 1e-9))
            previous = result.sent
        np.testing.assert_allclose(result.sent, target)
        np.testing.assert_allclose(result.state.positions, target, atol=0.06)
        assert result.limited == ()  # by the end nothing needed limiting
        assert np.all(result.state.ages_s < 1.0) and result.state.cycle == r.bus.cycle


def test_limits_report_what_they_changed(rig):
    with rig() as r:
        r.bus.open()
        r.bus.enable()
        targets = np.array(r.bus.setpoints)
        targets[0], targets[1], targets[6] = np.nan, 99.0, r.bus.setpoints[6] + 0.001
        result = r.bus.command(targets)
        reasons = dict(result.limited)
        assert reasons["left_joint1"] == "not finite: held"
        assert reasons["left_joint2"] == "99 outside [-1.56, 1.89]: clamped; faster than max_velocity: rate-limited"
        assert "left_gripper" not in reasons  # 1 mm in 10 ms is within 0.15 m/s
        with pytest.raises(BridgeError, match="expected 14 joint targets"):
            r.bus.command(np.zeros(7))


def test_shutdown_parks_then_disables(rig):
    with rig(positions=START) as r:
        with r.bus:
            r.bus.enable()
            for _ in range(5):
                r.bus.command(np.array(START))
        report = r.bus.report
        assert report.parked and not report.damped and report.done
        assert report.disabled == r.table.joints
        rest = np.array([m.rest for m in r.table.motors])
        commands = r.log.commands()
        first_disable = next(i for i, c in enumerate(commands) if c[1] == "DISABLE")
        assert all(c[1] != "MIT" for c in commands[first_disable:])  # disabled only after the last motion
        last_mit = {}
        for joint, f in r.log.mit_frames():
            last_mit[joint] = r.table.motor(joint).to_joint(f.position)
        np.testing.assert_allclose([last_mit[j] for j in r.table.joints], rest, atol=1e-3)  # parked at rest
        time.sleep(0.3)  # a joint disabled while still moving coasts on (RobStride's reset mode has no brake): let it
        positions = r.positions()
        for m in r.table.motors:
            assert abs(positions[m.joint] - m.rest) * m.scale <= m.park_tolerance + 0.05, m.joint
        assert r.all_disabled()


def test_ctrl_c_parks_and_disables(rig):
    with rig(positions=START) as r:
        with pytest.raises(KeyboardInterrupt):
            with r.bus:
                r.bus.enable()
                raise KeyboardInterrupt
        assert r.bus.report.reason == "interrupted (Ctrl-C)" and r.bus.report.parked
        assert r.all_disabled()


def test_estop_is_done_only_when_answered(rig):
    with rig(positions=START) as r:
        r.bus.open()
        r.bus.enable()
        report = r.bus.estop()
        assert report.done and report.damped and not report.parked
        assert r.all_disabled()
        after = [f for _, f in r.log.mit_frames()][-14:]
        assert all(f.kp == 0.0 and f.kd > 0.0 for f in after)  # the last motion frames damp
    with rig(positions=START) as r:
        r.bus.open()
        r.bus.enable()
        r.firmware.silence("right_joint1")
        report = r.bus.estop()
        assert not report.done and report.unanswered == ("right_joint1",)
        with pytest.raises(BridgeError, match="this one is off"):
            r.bus.command(np.zeros(14))


def test_dry_run_enables_nothing(rig):
    start = np.array(START)
    start[[1, 2, 8, 9]] = 0.0  # unpowered, gravity-loaded joints would sink: start them hanging
    with rig(positions=start, dry_run=True) as r:
        r.bus.open()
        state = r.bus.enable()
        np.testing.assert_allclose(state.positions, start, atol=1e-3)
        result = r.bus.command(start + 0.5)
        assert result.limited and len(r.bus.dry_run_frames) == 14
        assert np.all(np.abs(result.sent - start) <= np.array([m.max_velocity for m in r.table.motors]) * 0.01 + 1e-3)
        r.bus.close()
        # state requests only (Damiao: register refreshes on 0x7FF; RobStride: stops), nothing cleared, enabled or commanded
        assert {c for _, c in r.log.commands()} <= {"OTHER", "DISABLE"}
        assert r.all_disabled()


def test_command_before_enable_and_after_a_trip(rig):
    with rig() as r:
        r.bus.open()
        with pytest.raises(BridgeError, match="call enable"):
            r.bus.command(np.zeros(14))
        r.bus.enable()
        fault = r.family.faults()[2]
        r.firmware.inject_fault("left_joint1", fault)
        with pytest.raises(SafeStateError):
            r.bus.hold()
        with pytest.raises(SafeStateError, match=fault.name):
            r.bus.hold()
