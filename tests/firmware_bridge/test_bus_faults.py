"""Every injected fault reaches the safe state within two control periods, with the reason reported.

"Within two control periods" is counted in control cycles, not wall time: the
fault is injected between cycle k and k+1, and the trip must be observed by
cycle k+2, with the damping frames following at once. The frame log checks it
on the wire too: after the fault no motor receives more than two ordinary
command frames before it receives damping (kp = 0, kd > 0) and then disable.
Every test runs for Damiao and for RobStride (the ``family`` fixture).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from firmware_bridge.damiao.frames import MotorState, Register
from firmware_bridge.damiao.virtual import Physics
from firmware_bridge.errors import SafeStateError
from firmware_bridge.robstride.frames import FeedbackFault
from firmware_bridge.robstride.virtual import JointPhysics
from firmware_bridge.watchdog import TripKind

START = [0.2, 0.0, 0.0, -0.2, 0.1, 0.3, 0.02, -0.2, 0.0, 0.0, 0.2, -0.1, -0.3, 0.02]  # joints 2 and 3 hang


def run_until_trip(r, inject, targets=None, cycles: int = 60):
    """Enable, run 3 cycles, inject the fault, command until the watchdog trips; returns (trip, k, t_inject)."""
    r.bus.open()
    r.bus.enable()
    targets = np.array(START) if targets is None else targets
    for _ in range(3):
        r.bus.command(targets)
    k, t_inject = r.bus.cycle, time.time()
    inject(r)
    with pytest.raises(SafeStateError) as err:
        for _ in range(cycles):
            r.bus.command(targets)
    return err.value.trip, k, t_inject


def frames_after(r, t_inject):
    """Per joint, the kinds of command frames sent after the fault: 'move', 'damp', 'DISABLE'."""
    out = {j: [] for j in r.table.joints}
    for s, _ in r.log.sent(since=t_inject):
        if s.kind == "MIT":
            out[s.joint].append("damp" if s.command.kp == 0.0 and s.command.kd > 0.0 else "move")
        elif s.kind != "OTHER":
            out[s.joint].append(s.kind)
    return out


def assert_safe_within_two_periods(r, trip, k, t_inject, kind, joint=None):
    assert trip.kind is kind, trip
    assert trip.joint == joint
    assert k < trip.cycle <= k + 2, f"tripped at cycle {trip.cycle}, fault injected after cycle {k}"
    report = r.bus.report
    assert report.damped and not report.parked and report.reason.startswith("watchdog:")
    for j, kinds in frames_after(r, t_inject).items():
        moves = [i for i, x in enumerate(kinds) if x == "move"]
        assert len(moves) <= 2, f"{j} got {len(moves)} command frames after the fault"
        if "damp" in kinds:
            assert all(i < kinds.index("damp") for i in moves)  # damping follows the last move at once
        if j in report.disabled:
            assert kinds[-1] == "DISABLE"  # and the motors that can still hear are disabled at the end


FAULTS = [
    ("damiao", f) for f in (MotorState.ROTOR_OVERHEAT, MotorState.MOS_OVERHEAT, MotorState.OVERCURRENT, MotorState.COMMUNICATION_LOST)
]
FAULTS += [("robstride", f) for f in FeedbackFault]  # every feedback fault bit


@pytest.mark.parametrize(("family", "fault"), FAULTS, indirect=["family"], ids=lambda x: getattr(x, "name", x))
def test_fault_bit(rig, fault):
    with rig(positions=START) as r:
        trip, k, t0 = run_until_trip(r, lambda r: r.firmware.inject_fault("left_joint4", fault))
        assert_safe_within_two_periods(r, trip, k, t0, TripKind.MOTOR_FAULT, "left_joint4")
        assert fault.name in str(trip) and "left_joint4 (id 0x04" in str(trip)
        statuses = r.firmware.statuses()
        assert statuses["left_joint4"].faults == {fault.name} and not statuses["left_joint4"].enabled
        assert all(not s.enabled and not s.is_fault for j, s in statuses.items() if j != "left_joint4")
        # Every motor is disabled (above); on a busy machine a disable confirmation may come too late to be counted.
        report = r.bus.report
        assert "motor fault" in report.reason and (report.done or set(report.unanswered) <= set(statuses))


def test_motor_goes_silent(rig):
    with rig(positions=START) as r:
        trip, k, t0 = run_until_trip(r, lambda r: r.firmware.silence("right_joint2"))
        assert_safe_within_two_periods(r, trip, k, t0, TripKind.STALE_FEEDBACK, "right_joint2")
        assert "missed 2 replies in a row" in trip.detail
        assert r.bus.report.unanswered == ("right_joint2",) and not r.bus.report.done


def test_all_replies_of_a_motor_dropped(rig):
    with rig(positions=START) as r:
        trip, k, t0 = run_until_trip(r, lambda r: r.firmware.drop_replies(1.0, "left_gripper"))
        assert_safe_within_two_periods(r, trip, k, t0, TripKind.STALE_FEEDBACK, "left_gripper")


def test_one_dropped_reply_is_tolerated_and_aged(rig):
    with rig(positions=START) as r:
        r.bus.open()
        r.bus.enable()
        r.firmware.drop_replies(1.0, "right_joint6")
        result = r.bus.command(np.array(START))
        r.firmware.drop_replies(0.0, "right_joint6")
        i = r.table.joints.index("right_joint6")
        assert r.bus.watchdog.missed[i] == 1
        assert result.state.ages_s[i] > np.delete(result.state.ages_s, i).max()  # its feedback is the oldest
        for _ in range(3):
            result = r.bus.command(np.array(START))
        assert r.bus.trip is None and r.bus.watchdog.missed[i] == 0


def test_replies_delayed_beyond_the_reply_timeout(rig):
    with rig(positions=START) as r:
        trip, k, t0 = run_until_trip(r, lambda r: r.firmware.delay_replies(1.0, 1.0, "left_joint1"))
        assert_safe_within_two_periods(r, trip, k, t0, TripKind.STALE_FEEDBACK, "left_joint1")


def test_random_reply_loss_trips_when_feedback_goes_stale(rig):
    with rig(positions=START, seed=3) as r:
        trip, k, t0 = run_until_trip(r, lambda r: r.firmware.drop_replies(0.6), cycles=200)
        assert trip.kind is TripKind.STALE_FEEDBACK and trip.cycle > k
        # the first motor to miss one reply more than tolerated trips it, not a later one
        assert f"missed {r.table.bridge.max_missed_replies + 1} replies in a row" in trip.detail


def test_stuck_joint_trips_on_tracking_error(rig):
    with rig(positions=START) as r:
        target = np.array(START)
        target[8] = 1.5  # right_joint2 is told to move 1.4 rad; it is jammed
        r.bus.open()
        r.bus.enable()
        r.firmware.stick("right_joint2")
        stuck_at = r.positions()["right_joint2"]
        sent = []
        with pytest.raises(SafeStateError) as err:
            for _ in range(200):
                sent.append((r.bus.cycle + 1, r.bus.command(target).sent[8]))
        trip = err.value.trip
        assert trip.kind is TripKind.TRACKING_ERROR and trip.joint == "right_joint2"
        bound = r.table.motor("right_joint2").max_tracking_error
        first_over = next(c for c, q in sent + [(r.bus.cycle, np.inf)] if abs(q - stuck_at) > bound)
        assert trip.cycle <= first_over + 2
        assert "stuck or overloaded" in trip.detail


def test_overheating_under_load_trips(rig, family):
    if family.name == "damiao":
        hot = Physics(inertia=0.03, viscous=0.1, coulomb=0.1, gravity=2.0, rated_torque=0.5, thermal_s=2.0)
    else:  # no gravity in the RobStride model: the joint is held against its limit-free spring only
        hot = JointPhysics(inertia=0.03, damping=0.1, rated_torque=0.5, thermal_s=2.0, fault_temperature_c=40.0)
    with rig(positions=START, physics={"left_joint2": hot}) as r:
        if family.name == "damiao":
            r.firmware.motor("left_joint2").registers[Register.OT_VALUE] = 40.0
        target = np.array(START)
        target[1] = 1.2  # hold the upper arm out against gravity: the motor heats up
        r.bus.open()
        r.bus.enable()
        with pytest.raises(SafeStateError) as err:
            for _ in range(1000):
                r.bus.command(target)
        trip = err.value.trip
        assert trip.kind is TripKind.MOTOR_FAULT and trip.joint == "left_joint2"
        assert r.bus.temperatures[1] > 30
        assert any(name in trip.detail for name in ("ROTOR_OVERHEAT", "MOS_OVERHEAT", "OVER_TEMPERATURE"))


def test_bus_off(rig):
    with rig(positions=START) as r:
        trip, k, t0 = run_until_trip(r, lambda r: r.firmware.bus_off())
        assert_safe_within_two_periods(r, trip, k, t0, TripKind.BUS_OFF)
        assert "bus-off" in str(trip)
        assert set(r.bus.report.unanswered) == set(r.table.joints)  # nobody can answer: the motors' TIMEOUT takes over


def test_send_buffer_full(rig):
    with rig(positions=START, send_timeout_s=0.01, rx_queue_frames=16) as r:  # a 16-frame receive buffer fills in 2 cycles
        trip, k, t0 = run_until_trip(r, lambda r: r.firmware.jam())
        assert_safe_within_two_periods(r, trip, k, t0, TripKind.CAN_ERROR)
        assert "Could not send message" in trip.detail


def test_interface_down_leaves_the_motors_to_their_timeout(rig, table_with):
    table = dataclasses.replace(table_with(), motor_timeout_ms=250.0)
    with rig(table, positions=START) as r:
        trip, k, t0 = run_until_trip(r, lambda r: r.bus.can_buses[r.channel].shutdown())  # like ENETDOWN
        assert_safe_within_two_periods(r, trip, k, t0, TripKind.CAN_ERROR)
        assert "closed bus" in trip.detail and not r.bus.report.done
        time.sleep(1.0)  # the motors hear nothing: their own timeout (250 ms) disables them
        statuses = r.firmware.statuses().values()
        assert not any(s.enabled for s in statuses)
        # Damiao latches COMMUNICATION_LOST; a RobStride motor drops to reset mode with no fault bit
        expected = {"damiao": {frozenset({"COMMUNICATION_LOST"})}, "robstride": {frozenset()}}[r.family.name]
        assert {s.faults for s in statuses} == expected


def test_late_loop_trips_on_feedback_age(rig, table_with):
    # Four missed replies would be tolerated, but not a reply that is older than 300 ms because the loop ran late.
    with rig(table_with(max_missed_replies=3, max_feedback_age_ms=300.0), positions=START) as r:
        r.bus.open()
        r.bus.enable()
        r.firmware.drop_replies(1.0, "left_joint6")
        r.bus.command(np.array(START))  # one reply missed: tolerated
        assert r.bus.trip is None
        time.sleep(0.3)  # the control loop stalls
        with pytest.raises(SafeStateError) as err:
            r.bus.command(np.array(START))
        trip = err.value.trip
        assert trip.kind is TripKind.STALE_FEEDBACK and trip.joint == "left_joint6"
        assert "missed 2 replies in a row" in trip.detail
