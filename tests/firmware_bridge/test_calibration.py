"""Calibration (firmware_bridge/calibration.py): readings -> table values, refusals, the file, and the bus's refusal to enable without one."""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from importlib import resources

import pytest

from firmware_bridge.bus import MotorBus
from firmware_bridge.calibration import Calibration, apply_calibration, calibrate, check_matches
from firmware_bridge.errors import CalibrationError, MotorSetupError, MotorTableError
from firmware_bridge.motor_table import MotorTable
from firmware_bridge.robstride.frames import MotorMode
from firmware_bridge.robstride.virtual import VirtualMotorSpec, VirtualRobstride

TABLE = MotorTable.load(resources.files("firmware_bridge").joinpath("diyrobot.toml"))
_channels = itertools.count()


def readings(table=TABLE, offset=0.3, widen=0.0):
    """Readings of a robot whose true zeros are ``offset`` off the table's: at rest, then swept through the table's range."""
    rest, lo, hi = {}, {}, {}
    for m in table.motors:
        a, b = sorted((m.to_motor(m.lower) + offset, m.to_motor(m.upper) + offset))
        rest[m.joint], lo[m.joint], hi[m.joint] = m.to_motor(m.rest) + offset, a - widen, b + widen
    return rest, lo, hi


def test_zero_offsets_come_from_the_rest_pose_and_limits_from_the_range_seen():
    rest, lo, hi = readings(offset=0.3)
    lo["left_joint4"] += 0.5  # the operator swept less of this joint: its soft limit narrows
    cal = calibrate(TABLE, rest, lo, hi, created="2026-01-01T00:00:00+00:00")
    table = apply_calibration(TABLE, cal)
    assert table.calibration == cal.source and table.calibration_required
    for m, raw in zip(table.motors, TABLE.motors):
        if not m.joint.endswith("gripper"):
            assert m.zero_offset == pytest.approx(raw.zero_offset + 0.3) and m.direction == raw.direction and m.scale == raw.scale
            assert m.to_joint(rest[m.joint]) == pytest.approx(raw.rest)  # the rest reading is the table's rest pose
    j4 = table.motor("left_joint4")
    assert j4.lower == pytest.approx(TABLE.motor("left_joint4").lower + 0.5) and j4.upper == pytest.approx(TABLE.motor("left_joint4").upper)


def test_the_gripper_range_is_its_full_travel_closed_at_the_end_nearer_rest():
    rest, lo, hi = readings(offset=0.0)
    # Measured: 1.5 rad of motor travel from 3.0 (closed, where it rests) down to 1.5 (open): direction -1.
    rest["left_gripper"], lo["left_gripper"], hi["left_gripper"] = 2.95, 1.5, 3.0
    g = apply_calibration(TABLE, calibrate(TABLE, rest, lo, hi)).motor("left_gripper")
    assert g.direction == -1 and g.scale == pytest.approx(1.5 / 0.04) and g.zero_offset == pytest.approx(3.0)
    assert g.to_motor(0.0) == pytest.approx(3.0) and g.to_motor(0.04) == pytest.approx(1.5)
    assert (g.lower, g.upper) == (0.0, 0.04)
    # A wider travel than the table assumed (3 rad for 0.04 m): the motor-side speed stays the table's.
    rest["right_gripper"], lo["right_gripper"], hi["right_gripper"] = 0.05, 0.0, 3.0
    r = apply_calibration(TABLE, calibrate(TABLE, rest, lo, hi)).motor("right_gripper")
    raw = TABLE.motor("right_gripper")
    assert r.direction == 1 and r.scale == pytest.approx(75.0) and r.zero_offset == pytest.approx(0.0)
    assert r.max_velocity * r.scale == pytest.approx(raw.max_velocity * raw.scale)


def test_a_range_wider_than_the_table_gives_no_wider_limits():
    rest, lo, hi = readings(widen=1.0)  # the joints went past the table's (the URDF's) limits
    table = apply_calibration(TABLE, calibrate(TABLE, rest, lo, hi))
    for m, raw in zip(table.motors, TABLE.motors):
        assert raw.lower <= m.lower < m.upper <= raw.upper and m.max_velocity <= raw.max_velocity
    # Even a calibration file edited to claim wider limits is bounded by the table when applied.
    cal = calibrate(TABLE, *readings())
    edited = dataclasses.replace(cal, joints=tuple(dataclasses.replace(j, lower=j.lower - 1, upper=j.upper + 1) for j in cal.joints))
    for m, raw in zip(apply_calibration(TABLE, edited).motors, TABLE.motors):
        assert raw.lower <= m.lower and m.upper <= raw.upper


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r, lo, hi: r.__setitem__("left_joint3", hi["left_joint3"] + 0.1), "left_joint3.measured_rest: "),
        (lambda r, lo, hi: hi.__setitem__("left_joint2", lo["left_joint2"] + math.radians(4)), "only 4.0 degrees"),
        (
            lambda r, lo, hi: hi.__setitem__("right_joint5", lo["right_joint5"]),
            "right_joint5.measured_max: the joint was never seen moving",
        ),
        (lambda r, lo, hi: lo.pop("right_joint1"), "right_joint1.measured_min: no position was read"),
    ],
)
def test_bad_recordings_are_refused_naming_the_joint_and_field(change, message):
    rest, lo, hi = readings()
    if "measured_rest" in message:  # a rest outside the range, the range itself fine
        rest["left_joint3"] = hi["left_joint3"] + 0.1
    else:
        change(rest, lo, hi)
    with pytest.raises(CalibrationError, match="^the recording: ") as err:
        calibrate(TABLE, rest, lo, hi)
    assert message in str(err.value)


def test_a_calibration_for_another_table_is_refused(tmp_path):
    cal = calibrate(TABLE, *readings())
    other = dataclasses.replace(TABLE, motors=(dataclasses.replace(TABLE.motors[0], motor_id=9), *TABLE.motors[1:]), source="other.toml")
    with pytest.raises(CalibrationError, match=r"joint\[0\]: left_joint1 \(motor id 1\) but other.toml has left_joint1 \(motor id 9\)"):
        apply_calibration(other, cal)
    with pytest.raises(CalibrationError, match="calibrates 14 joints, damiao.toml has 7"):
        check_matches(dataclasses.replace(TABLE, motors=TABLE.motors[:7], source="damiao.toml"), cal)
    renamed = dataclasses.replace(TABLE, motors=(*TABLE.motors[:-1], dataclasses.replace(TABLE.motors[-1], joint="right_claw")))
    with pytest.raises(CalibrationError, match="joint\\[13\\]: right_gripper"):
        check_matches(renamed, cal)


def test_round_trip_and_damaged_files(tmp_path):
    cal = calibrate(TABLE, *readings(), created="2026-01-01T00:00:00+00:00")
    path = cal.write(tmp_path / "cal.toml")
    back = Calibration.read(path)
    assert back.joints == cal.joints and back.table == cal.table and back.created == cal.created and back.source == str(path)
    text = path.read_text()
    half = tmp_path / "half.toml"
    half.write_text(text[: len(text) // 2].rsplit("\n", 2)[0] + "\n")  # cut mid-file, at a line end: valid TOML, missing fields
    with pytest.raises(CalibrationError, match=rf"^{half}: joint\[\d+\] \(\w+\)\.\w+: missing \(required\)"):
        Calibration.read(half)
    torn = tmp_path / "torn.toml"
    torn.write_text(text[: len(text) // 2] + ' = "')  # cut mid-line
    with pytest.raises(CalibrationError, match=rf"^{torn}: not valid TOML .*make a new one with kinrt-edge calibrate"):
        Calibration.read(torn)
    edited = tmp_path / "edited.toml"
    edited.write_text(text.replace("direction = 1", "direction = 2", 1))
    with pytest.raises(CalibrationError, match=r"joint\[0\] \(left_joint1\)\.direction: must be 1 or -1, got 2"):
        Calibration.read(edited)
    narrow = tmp_path / "narrow.toml"
    j = cal.joints[0]
    narrow.write_text(text.replace(f"measured_max = {j.measured_max!r}", f"measured_max = {j.measured_min + 0.05!r}", 1))
    with pytest.raises(CalibrationError, match=r"left_joint1\)\.measured_max: the joint moved through only 2\.9 degrees"):
        Calibration.read(narrow)
    with pytest.raises(CalibrationError, match="cannot read calibration .*missing.toml: No such file"):
        Calibration.read(tmp_path / "missing.toml")


def test_a_refused_calibration_writes_nothing_and_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "cal.toml"
    calibrate(TABLE, *readings(offset=0.1)).write(path)
    before = path.read_text()
    rest, lo, hi = readings()
    rest["left_joint1"] = 9.0
    with pytest.raises(CalibrationError):
        calibrate(TABLE, rest, lo, hi).write(path)
    # A write that fails half-way (here: the rename) leaves the old file and no temp file behind.
    monkeypatch.setattr("os.replace", lambda *a: (_ for _ in ()).throw(OSError("disk full")))
    with pytest.raises(OSError):
        calibrate(TABLE, *readings(offset=0.2)).write(path)
    assert path.read_text() == before and sorted(p.name for p in tmp_path.iterdir()) == ["cal.toml"]


def test_a_table_key_declares_the_need_and_only_true_or_false_is_taken():
    assert TABLE.calibration_required and TABLE.calibration is None
    assert not MotorTable.default().calibration_required  # the Damiao demo table needs none
    text = resources.files("firmware_bridge").joinpath("diyrobot.toml").read_text()
    with pytest.raises(MotorTableError, match=r"^x: calibration.required: must be true or false, got 'yes'"):
        MotorTable.from_toml(text.replace("required = true", 'required = "yes"'), source="x")
    with pytest.raises(MotorTableError, match=r"^x: calibration.needed: unknown field"):
        MotorTable.from_toml(text.replace("required = true", "needed = true"), source="x")


def left_arm(table: MotorTable) -> MotorTable:
    """The left arm on the robot channel (a virtual bus) instead of its AT adapter."""
    return dataclasses.replace(table, motors=tuple(dataclasses.replace(m, channel=None) for m in table.motors[:7]), channels=())


def test_the_bus_refuses_to_enable_an_uncalibrated_table_and_reads_it_passively():
    channel = f"calibration-bus-{next(_channels)}"
    table = left_arm(TABLE)
    specs = [VirtualMotorSpec(m.motor_id, m.joint, m.ranges, position=m.to_motor(m.rest) + 0.25) for m in table.motors]
    with VirtualRobstride(specs, channel) as arm:
        with MotorBus(table, channel, interface="virtual", period_s=0.02, reply_timeout_s=0.25) as bus:
            raw = bus.read_passive()  # motor rad, no soft-limit check, nothing enabled
            assert raw == pytest.approx({m.joint: m.to_motor(m.rest) + 0.25 for m in table.motors}, abs=1e-3)
            with pytest.raises(MotorSetupError, match="needs a calibration before its motors may be enabled.*kinrt-edge calibrate"):
                bus.enable()
        assert set(arm.modes().values()) == {MotorMode.RESET}  # never enabled
        # Calibrated, the same motors enable and read the rest pose.
        rest = {m.joint: m.to_motor(m.rest) + 0.25 for m in table.motors}
        lo = {m.joint: min(m.to_motor(m.lower), m.to_motor(m.upper)) + 0.25 for m in table.motors}
        hi = {m.joint: max(m.to_motor(m.lower), m.to_motor(m.upper)) + 0.25 for m in table.motors}
        calibrated = apply_calibration(table, calibrate(table, rest, lo, hi))
        with MotorBus(calibrated, channel, interface="virtual", period_s=0.02, reply_timeout_s=0.25) as bus:
            assert bus.enable().positions == pytest.approx([m.rest for m in table.motors], abs=2e-3)
        assert bus.report.parked and not arm.errors


def test_a_dry_run_of_an_uncalibrated_table_reports_joints_outside_limits_instead_of_refusing():
    channel = f"calibration-dry-{next(_channels)}"
    table = left_arm(TABLE)
    specs = [VirtualMotorSpec(m.motor_id, m.joint, m.ranges, position=m.to_motor(m.rest)) for m in table.motors]
    specs[2] = dataclasses.replace(specs[2], position=-1.5)  # left_joint3 reads below its -0.49 soft limit
    with VirtualRobstride(specs, channel) as arm:
        with MotorBus(table, channel, interface="virtual", period_s=0.02, reply_timeout_s=0.25, dry_run=True) as bus:
            bus.enable()
            assert len(bus.warnings) == 1 and "left_joint3" in bus.warnings[0] and "uncalibrated" in bus.warnings[0]
            bus.command([m.rest for m in table.motors])  # computed, never sent as motion
        assert set(arm.modes().values()) == {MotorMode.RESET}
        # Once calibrated the same reading is refused as ever, dry run or not.
        calibrated = dataclasses.replace(table, calibration="test")
        with MotorBus(calibrated, channel, interface="virtual", period_s=0.02, reply_timeout_s=0.25, dry_run=True) as bus:
            with pytest.raises(MotorSetupError, match="left_joint3 .* outside their soft limits|joints outside their soft limits"):
                bus.enable()


def test_a_hand_moves_a_disabled_virtual_motor_never_an_enabled_one():
    from firmware_bridge.robstride.frames import HOST_ID, encode_enable
    from firmware_bridge.robstride.virtual import VirtualRobstrideMotor

    motor = VirtualRobstrideMotor(VirtualMotorSpec(3, "left_joint3", position=0.5), HOST_ID, time.monotonic(), 1000.0)
    assert motor.back_drive(1.2, time.monotonic()) and motor.position == pytest.approx(1.2)
    frame = encode_enable(3, HOST_ID)
    motor.handle(frame.arbitration_id, frame.data, time.monotonic())
    assert motor.mode is MotorMode.MOTOR
    assert not motor.back_drive(0.0, time.monotonic()) and motor.position == pytest.approx(1.2, abs=1e-3)  # the motor holds it
