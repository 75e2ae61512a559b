"""The bus's guarantees for every motor family: a small Damiao table and a small RobStride table, one driver.

Each runs against its own virtual firmware (``VirtualFirmware``, ``VirtualRobstride``) on a
python-can ``virtual`` bus; a third bus logs every frame, decoded by the family's protocol module.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
import threading
import time

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_bridge.bus import MotorBus
from firmware_bridge.damiao import frames as dm
from firmware_bridge.damiao.virtual import VirtualFirmware
from firmware_bridge.errors import MotorSetupError, MotorSilentError, SafeStateError
from firmware_bridge.motor_table import MotorTable
from firmware_bridge.robstride import frames as rs
from firmware_bridge.robstride.virtual import VirtualMotorSpec, VirtualRobstride
from firmware_bridge.watchdog import TripKind

BRIDGE = """
[bus]
motor_timeout_ms = 1000.0

[bridge]
enable_ramp_s = 0.05
damping_s = 0.05
park_timeout_s = 5.0
max_feedback_age_ms = 2000.0
"""

DAMIAO = BRIDGE + "".join(
    f"""
[[motor]]
joint = "j{k}"
motor_id = {k}
master_id = {0x10 + k}
model = "DM4310"
kp = 20.0
kd = 1.0
lower = -1.5
upper = 1.5
max_velocity = 2.0
"""
    for k in (1, 2, 3)
)

ROBSTRIDE = BRIDGE + "".join(
    f"""
[[motor]]
joint = "j{k}"
family = "robstride"
motor_id = {k}
model = "O3"
kp = 20.0
kd = 1.0
lower = -1.5
upper = 1.5
max_velocity = 2.0
limit_spd = 6.0
limit_cur = 10.0
limit_torque = 8.0
"""
    for k in (1, 2, 3)
)

START = [0.3, -0.2, 0.5]
_channels = itertools.count()


@pytest.fixture(autouse=True)
def no_leaks(no_can_leaks):
    yield


@dataclasses.dataclass(frozen=True)
class Sent:
    joint: str
    kind: str  # "MIT", "ENABLE", "DISABLE", "CLEAR", "OTHER"
    position: float = math.nan  # joint units (MIT only)
    velocity: float = math.nan
    kp: float = math.nan
    kd: float = math.nan
    torque: float = math.nan


def decode_host_frame(table: MotorTable, msg: can.Message) -> Sent | None:
    """What the host sent to which motor, or None for a motor's reply."""
    if msg.is_extended_id:
        parts = rs.split_id(msg.arbitration_id)
        by_id = {m.motor_id: m for m in table.motors}
        if parts.comm_type == rs.CommType.MIT_CONTROL:
            m = by_id[parts.target]
            c = rs.decode_mit(msg.arbitration_id, msg.data, m.ranges).command
            return Sent(m.joint, "MIT", m.to_joint(c.position), m.velocity_to_joint(c.velocity), c.kp, c.kd, c.torque)
        if parts.target == rs.HOST_ID or parts.target not in by_id:
            return None
        m = by_id[parts.target]
        if parts.comm_type == rs.CommType.ENABLE:
            return Sent(m.joint, "ENABLE")
        if parts.comm_type == rs.CommType.STOP:
            return Sent(m.joint, "CLEAR" if rs.decode_stop(msg.arbitration_id, msg.data).clear_faults else "DISABLE")
        return Sent(m.joint, "OTHER")
    by_id = {m.motor_id: m for m in table.motors}
    m = by_id.get(msg.arbitration_id)
    if m is None:
        return None if msg.arbitration_id != dm.REGISTER_ID else Sent("?", "OTHER")
    cmd = dm.decode_system(msg.data)
    if cmd is None:
        c = dm.decode_mit(msg.data, m.ranges)
        return Sent(m.joint, "MIT", m.to_joint(c.position), m.velocity_to_joint(c.velocity), c.kp, c.kd, c.torque)
    names = {dm.SystemCommand.ENABLE: "ENABLE", dm.SystemCommand.DISABLE: "DISABLE", dm.SystemCommand.CLEAR_ERROR: "CLEAR"}
    return Sent(m.joint, names.get(cmd, "OTHER"))


def quantum(m, field: str) -> float:
    """One encoding step of a field, in joint units for position/velocity."""
    r = m.ranges
    if m.family == "robstride":
        return {"q": rs.step(-r.pmax, r.pmax) / m.scale, "v": rs.step(-r.vmax, r.vmax) / m.scale, "kp": rs.step(0, r.kpmax)}[field]
    return {"q": dm.step(-r.pmax, r.pmax, 16) / m.scale, "v": dm.step(-r.vmax, r.vmax, 12) / m.scale, "kp": dm.step(0, dm.KP_MAX, 12)}[
        field
    ]


class Log(can.Listener):
    def __init__(self, channel: str, table: MotorTable):
        self.table, self.frames, self._lock = table, [], threading.Lock()
        self._bus = can.Bus(interface="virtual", channel=channel)
        self._notifier = can.Notifier(self._bus, [self], timeout=0.05)
        self.bus: MotorBus | None = None

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            self.frames.append(msg)

    def sent(self) -> list[Sent]:
        """Every host frame so far, once the log has caught up with what the bridge sent."""
        deadline = time.monotonic() + 5.0
        while True:
            with self._lock:
                out = [s for s in (decode_host_frame(self.table, f) for f in self.frames if not f.is_error_frame) if s is not None]
            if len(out) >= self.bus.frames_sent or time.monotonic() > deadline:
                return out
            time.sleep(0.01)

    def close(self) -> None:
        self._notifier.stop()
        self._bus.shutdown()


@dataclasses.dataclass
class Family:
    name: str
    table: MotorTable

    def firmware(self, channel: str, positions):
        if self.name == "damiao":
            return VirtualFirmware(self.table, channel, positions=positions)
        specs = [VirtualMotorSpec(m.motor_id, m.joint, m.ranges, position=m.to_motor(q)) for m, q in zip(self.table.motors, positions)]
        return VirtualRobstride(specs, channel)

    def inject_fault(self, fw, joint: str) -> str:
        """Latch an overcurrent fault; returns the name the trip must carry."""
        if self.name == "damiao":
            fw.inject_fault(joint, dm.MotorState.OVERCURRENT)
        else:
            fw.inject_fault(joint, rs.FeedbackFault.OVERCURRENT)
        return "OVERCURRENT"

    def all_off(self, fw) -> bool:
        """No motor drives its joint (a faulted one stays latched in its fault, but never enabled)."""
        if self.name == "damiao":
            return dm.MotorState.ENABLED not in set(fw.states().values())
        return rs.MotorMode.MOTOR not in set(fw.modes().values())

    def all_disabled(self, fw) -> bool:
        if self.name == "damiao":
            return set(fw.states().values()) == {dm.MotorState.DISABLED}
        return set(fw.modes().values()) == {rs.MotorMode.RESET}


FAMILIES = [
    Family("damiao", MotorTable.from_toml(DAMIAO, "damiao.toml")),
    Family("robstride", MotorTable.from_toml(ROBSTRIDE, "robstride.toml")),
]


@pytest.fixture(params=FAMILIES, ids=lambda f: f.name)
def family(request) -> Family:
    return request.param


@contextlib.contextmanager
def rig(family: Family, positions=START):
    channel = f"bridge-family-{next(_channels)}"
    fw = family.firmware(channel, positions).start()
    log = Log(channel, family.table)
    bus = MotorBus(family.table, channel, interface="virtual", period_s=0.01, reply_timeout_s=0.25)
    log.bus = bus
    try:
        yield fw, bus, log
    finally:
        try:
            bus.close()
        finally:
            log.close()
            fw.stop()
    assert fw.errors == [], f"the virtual firmware broke on frames: {fw.errors}"


def test_safe_enable_no_stiff_frame_before_enable_and_first_stiff_setpoint_is_the_measured_pose(family):
    with rig(family) as (fw, bus, log):
        bus.open()
        state = bus.enable()
        np.testing.assert_allclose(state.positions, START, atol=0.02)
        sent = log.sent()
        for k, m in enumerate(family.table.motors):
            mine = [s for s in sent if s.joint == m.joint]
            first_enable = next(i for i, s in enumerate(mine) if s.kind == "ENABLE")
            assert "CLEAR" in {s.kind for s in mine[:first_enable]}  # faults cleared before enabling
            assert all(s.kind != "MIT" for s in mine[:first_enable])  # no command at all before enable
            mit = [s for s in mine if s.kind == "MIT"]
            assert mit[0].kp == 0.0  # damping only while the pose is read
            stiff = [s for s in mit if s.kp > 0]
            assert stiff[0].position == pytest.approx(START[k], abs=0.02)
            assert all(abs(s.position - stiff[0].position) <= 2 * quantum(m, "q") for s in stiff)  # no jump
            assert stiff[-1].kp == pytest.approx(m.kp, abs=quantum(m, "kp"))


def test_robstride_start_up_sets_motion_mode_timeout_and_the_tables_motor_side_limits():
    fam = FAMILIES[1]
    with rig(fam) as (fw, bus, log):
        fw.motor("j2").params[rs.Param.RUN_MODE] = rs.RunMode.VELOCITY
        bus.open()
        for m in fam.table.motors:
            p = fw.motor(m.joint).params
            assert p[rs.Param.RUN_MODE] == rs.RunMode.MOTION
            assert p[rs.Param.CAN_TIMEOUT] == round(fam.table.motor_timeout_ms * 1e-3 * rs.CAN_TIMEOUT_COUNTS_PER_S)
            assert (p[rs.Param.LIMIT_SPD], p[rs.Param.LIMIT_CUR], p[rs.Param.LIMIT_TORQUE]) == pytest.approx((6.0, 10.0, 8.0))


def test_robstride_motor_refusing_a_limit_refuses_the_start_naming_it():
    fam = FAMILIES[1]
    with rig(fam) as (fw, bus, log):
        fw.motor("j3").mode = rs.MotorMode.MOTOR  # a running motor refuses a run_mode change
        fw.motor("j3").params[rs.Param.RUN_MODE] = rs.RunMode.VELOCITY
        with pytest.raises(MotorSetupError, match=r"j3 \(id 0x03 .*run_mode reads 2 after writing 0"):
            bus.open()


wild = st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300]), st.floats(-4.0, 4.0))
targets = st.lists(st.lists(wild, min_size=3, max_size=3), min_size=1, max_size=6)


def test_no_setpoint_beyond_the_tables_limits_or_rate_limit(family):
    with rig(family) as (fw, bus, log):
        bus.open()
        bus.enable()

        @settings(max_examples=25, deadline=None, database=None)
        @given(sequence=targets)
        def drive(sequence):
            for t in sequence:
                bus.command(np.array(t, dtype=float))

        drive()
        bus.close()
        assert bus.trip is None and bus.report.parked
        sent = log.sent()
    last: dict[str, float] = {}
    checked = 0
    for s in sent:
        if s.kind != "MIT":
            continue
        m = family.table.motor(s.joint)
        eq = quantum(m, "q")
        assert m.lower - eq <= s.position <= m.upper + eq, s
        assert abs(s.velocity) <= m.max_velocity + quantum(m, "v"), s
        assert s.kp <= m.kp + quantum(m, "kp") and abs(s.torque) < 0.01, s
        if s.joint in last:
            assert abs(s.position - last[s.joint]) <= m.max_velocity * bus.period_s + 2 * eq, s
        last[s.joint] = s.position
        checked += 1
    assert checked > 3 * 25


def test_injected_fault_reaches_the_safe_state_within_two_periods_named(family):
    with rig(family) as (fw, bus, log):
        bus.open()
        bus.enable()
        for _ in range(3):
            bus.hold()
        k = bus.cycle
        name = family.inject_fault(fw, "j2")
        with pytest.raises(SafeStateError) as err:
            for _ in range(10):
                bus.hold()
        trip = err.value.trip
        assert trip.kind is TripKind.MOTOR_FAULT and trip.joint == "j2" and name in trip.detail
        assert k < trip.cycle <= k + 2
        assert bus.report.damped and not bus.report.parked
        assert family.all_off(fw)


def test_a_motor_leaving_motion_mode_trips_naming_it():
    fam = FAMILIES[1]
    with rig(fam) as (fw, bus, log):
        bus.open()
        bus.enable()
        bus.hold()
        k = bus.cycle
        fw.reset_mode("j1")
        with pytest.raises(SafeStateError, match=r"j1 .*DISABLED \(mode RESET\)") as err:
            for _ in range(10):
                bus.hold()
        assert err.value.trip.kind is TripKind.MOTOR_DISABLED and err.value.trip.cycle <= k + 2


@pytest.mark.parametrize("bit", list(rs.FeedbackFault), ids=lambda b: b.name)
def test_every_robstride_fault_bit_trips_naming_it(bit):
    fam = FAMILIES[1]
    with rig(fam) as (fw, bus, log):
        bus.open()
        bus.enable()
        fw.inject_fault("j3", bit)
        with pytest.raises(SafeStateError, match=rf"j3 .*{bit.name}") as err:
            for _ in range(10):
                bus.hold()
        assert err.value.trip.kind is TripKind.MOTOR_FAULT
        assert fam.all_off(fw)


def test_all_motors_disabled_at_the_end(family):
    with rig(family) as (fw, bus, log):
        bus.open()
        bus.enable()
        bus.command([0.0, 0.0, 0.0])
        report = bus.close()
        assert report.done and report.parked and set(report.disabled) == set(family.table.joints)
        assert family.all_disabled(fw)
        assert [s.kind for s in log.sent() if s.joint == "j1"][-1] == "DISABLE"


def test_a_silent_motor_refuses_the_start_naming_it(family):
    with rig(family) as (fw, bus, log):
        bus.open()
        fw.silence("j3")
        with pytest.raises(MotorSilentError, match=r"j3 \(id 0x03 on bridge-family-\d+\)") as err:
            bus.enable()
        assert err.value.joints == ("j3",)
        assert all(s.kind != "MIT" for s in log.sent())
        assert family.all_off(fw)


def test_dry_run_enables_nothing_and_commands_nothing(family):
    with rig(family) as (fw, bus, log):
        bus = MotorBus(family.table, bus.channel, interface="virtual", period_s=0.01, reply_timeout_s=0.25, dry_run=True)
        log.bus = bus
        with bus:
            state = bus.enable()
            np.testing.assert_allclose(state.positions, START, atol=0.02)
            result = bus.command([9.0, 0.0, 0.0])
            assert result.limited and len(bus.dry_run_frames) == 3
        assert {s.kind for s in log.sent()} <= {"DISABLE", "OTHER"}  # state requests and register reads only
        assert family.all_disabled(fw)


def test_a_robstride_fault_report_without_a_feedback_bit_trips_naming_its_fault_word_bit():
    fam = FAMILIES[1]
    with rig(fam) as (fw, bus, log):
        bus.open()
        bus.enable()
        bus.hold()
        k = bus.cycle
        fw.inject_fault("j2", word=rs.FaultWord.OVERVOLTAGE)  # the feedback frame carries no over-voltage bit
        with pytest.raises(SafeStateError, match=r"j2 .*reports OVERVOLTAGE") as err:
            for _ in range(10):
                bus.hold()
        assert err.value.trip.kind is TripKind.MOTOR_FAULT and err.value.trip.cycle <= k + 2
        assert fam.all_off(fw)


def test_a_robstride_warning_alone_does_not_trip():
    fam = FAMILIES[1]
    with rig(fam) as (fw, bus, log):
        bus.open()
        bus.enable()
        fw.warn("j1")
        for _ in range(5):
            bus.hold()
        assert bus.trip is None


def test_one_bus_drives_both_families_on_their_own_channels():
    n = next(_channels)
    dm_ch, rs_ch = f"bridge-mixed-dm-{n}", f"bridge-mixed-rs-{n}"
    dm_table, rs_table = FAMILIES[0].table, FAMILIES[1].table
    mixed = dataclasses.replace(
        dm_table,
        motors=tuple(dataclasses.replace(m, channel=dm_ch) for m in dm_table.motors)
        + tuple(dataclasses.replace(m, joint=f"r{m.joint}", channel=rs_ch) for m in rs_table.motors),
    )
    dm_fw = VirtualFirmware(dataclasses.replace(mixed, motors=mixed.motors[:3]), dm_ch, positions=START).start()
    specs = [VirtualMotorSpec(m.motor_id, m.joint, m.ranges, position=m.to_motor(q)) for m, q in zip(mixed.motors[3:], START)]
    rs_fw = VirtualRobstride(specs, rs_ch).start()
    try:
        with MotorBus(mixed, "unused", interface="virtual", period_s=0.01, reply_timeout_s=0.25) as bus:
            state = bus.enable()
            np.testing.assert_allclose(state.positions, START + START, atol=0.02)
            for _ in range(5):
                bus.command(np.zeros(6))
            assert rs_fw.motor("rj1").params[rs.Param.LIMIT_TORQUE] == pytest.approx(8.0)
            assert dm_fw.states()["j1"] is dm.MotorState.ENABLED and rs_fw.modes()["rj1"] is rs.MotorMode.MOTOR
        assert bus.report.done and bus.report.parked
        assert FAMILIES[0].all_disabled(dm_fw) and FAMILIES[1].all_disabled(rs_fw)
    finally:
        dm_fw.stop()
        rs_fw.stop()
    assert dm_fw.errors == [] and rs_fw.errors == []
