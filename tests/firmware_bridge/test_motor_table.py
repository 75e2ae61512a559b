"""The motor table: the shipped default, its agreement with the joint order and the URDF, and validation."""

import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from firmware_bridge.damiao.table_rules import MODELS as MOTOR_MODELS
from firmware_bridge.errors import MotorTableError
from firmware_bridge.motor_table import MotorTable
from kinrt_edge.core.joints import GRIPPER_INDICES, JOINT_NAMES

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = (ROOT / "firmware_bridge" / "motors.toml").read_text()


def test_default_table_layout():
    table = MotorTable.default()
    assert table.joints == JOINT_NAMES
    assert [m.motor_id for m in table.motors] == list(range(0x01, 0x0F))
    assert [m.master_id for m in table.motors] == list(range(0x11, 0x1F))
    assert {m.channel for m in table.motors} == {None}  # all on the channel --robot names
    assert table.bitrate == 1_000_000 and table.motor_timeout_ms > 0
    for m in table.motors:
        assert m.ranges == MOTOR_MODELS[m.model]
        assert m.lower <= m.rest <= m.upper
    grippers = [table.motors[i] for i in GRIPPER_INDICES]
    assert all(g.scale > 1 for g in grippers)  # finger metres -> motor radians


def test_gripper_scaling_maps_metres_to_radians():
    g = MotorTable.default().motor("left_gripper")
    assert g.to_motor(0.02) == pytest.approx(0.02 * g.scale * g.direction + g.zero_offset)
    assert g.to_joint(g.to_motor(0.0314)) == pytest.approx(0.0314)
    assert g.velocity_to_joint(g.velocity_to_motor(0.05)) == pytest.approx(0.05)


def urdf_limits() -> dict[str, tuple[float, float, float]]:
    root = ET.parse(ROOT / "urdf" / "diyrobot.urdf").getroot()
    out = {}
    for joint in root.iter("joint"):
        limit = joint.find("limit")
        if limit is not None and joint.find("mimic") is None:
            out[joint.get("name")] = (float(limit.get("lower")), float(limit.get("upper")), float(limit.get("velocity")))
    return out


def test_soft_limits_lie_inside_the_urdf():
    limits = urdf_limits()
    for m in MotorTable.default().motors:
        lower, upper, velocity = limits[m.joint]
        assert lower <= m.lower < m.upper <= upper, f"{m.joint}: soft [{m.lower}, {m.upper}] vs URDF [{lower}, {upper}]"
        assert m.max_velocity <= velocity, f"{m.joint}: rate limit {m.max_velocity} above the URDF's {velocity}"


def test_two_channel_split_table_loads():
    text = DEFAULT.replace('joint = "left_', 'channel = "can0"\njoint = "left_').replace(
        'joint = "right_', 'channel = "can1"\njoint = "right_'
    )
    # the right arm reuses ids 0x01-0x07 / 0x11-0x17 on its own bus
    for k in range(7):
        text = text.replace(f"motor_id = 0x{0x08 + k:02X}", f"motor_id = 0x{0x01 + k:02X}")
        text = text.replace(f"master_id = 0x{0x18 + k:02X}", f"master_id = 0x{0x11 + k:02X}")
    table = MotorTable.from_toml(text, "split.toml")
    assert {m.channel for m in table.motors[:7]} == {"can0"} and {m.channel for m in table.motors[7:]} == {"can1"}
    assert table.motor("right_joint1").motor_id == 0x01


@pytest.mark.parametrize(
    "old, new, message",
    [
        ("kp = 40.0", "kp = 600.0", r"motor\[0\] \(left_joint1\)\.kp: must lie in \[0, 500\]"),
        ("kp = 40.0", 'kp = "stiff"', r"left_joint1\)\.kp: must be a number"),
        ('model = "DM4340"', 'model = "DM9999"', r"left_joint1\)\.model: unknown model 'DM9999'"),
        ("direction = 1", "direction = 2", r"left_joint1\)\.direction: must be 1 or -1"),
        ("lower = -2.59", "lower = 2.6", r"left_joint1\)\.upper: must be greater than lower"),
        ("rest = 0.0", "rest = 9.0", r"left_joint1\)\.rest: must lie in"),
        ("master_id = 0x11", "master_id = 0x12", r"motor\[1\] \(left_joint2\)\.master_id: id 0x012 .* already"),
        ("master_id = 0x11", "master_id = 0x02", r"left_joint2\)\.motor_id: id 0x002 .* already the master id of left_joint1"),
        ('joint = "left_joint2"', 'joint = "left_joint1"', r"motor\[1\] \(left_joint1\)\.joint: 'left_joint1' already used"),
        ("kp = 40.0", "kpp = 40.0", r"left_joint1\)\.kpp: unknown field"),
        ("max_velocity = 3.0", "max_velocity = 20.0", r"left_joint1\)\.max_velocity: maps to 20 rad/s, beyond"),
        ("upper = 2.59", "upper = 13.0", r"left_joint1\)\.upper: maps to motor position 13"),
        ("motor_id = 0x01", "motor_id = 0x800", r"left_joint1\)\.motor_id: must lie in \[1, 2046\]"),
        ("bitrate = 1_000_000", "bitrate = true", r"bus\.bitrate: must be an integer"),
        ("damping_kd = 1.0", "damping_kd = 0.0", r"bridge\.damping_kd: must lie in \(0, 5\]"),
        ("[bus]", "[buss]", r"file\.buss: unknown field"),
        ("[bus]", "[bus", r"not valid TOML"),
    ],
)
def test_invalid_tables_name_the_field(old, new, message):
    assert old in DEFAULT
    with pytest.raises(MotorTableError, match=message) as err:
        MotorTable.from_toml(DEFAULT.replace(old, new, 1), "bad.toml")
    assert str(err.value).startswith("bad.toml")


def test_missing_required_field():
    text = DEFAULT.replace("kd = 1.5\n", "", 1)
    with pytest.raises(MotorTableError, match=r"motor\[0\] \(left_joint1\)\.kd: missing"):
        MotorTable.from_toml(text, "bad.toml")


def test_missing_file(tmp_path):
    with pytest.raises(MotorTableError, match="cannot read motor table"):
        MotorTable.load(tmp_path / "nope.toml")


def test_custom_model_section(tmp_path):
    text = DEFAULT.replace("[bus]", "[models.DM4340]\npmax = 12.5\nvmax = 8.0\ntmax = 28.0\n\n[bus]")
    path = tmp_path / "motors.toml"
    path.write_text(text)
    table = MotorTable.load(path)
    assert table.motor("left_joint1").ranges.vmax == 8.0 and table.source == str(path)


ROBSTRIDE_MOTOR = """
[[motor]]
joint = "a1"
family = "robstride"
motor_id = 5
model = "O3"
kp = 20.0
kd = 1.0
lower = -1.0
upper = 1.0
max_velocity = 2.0
limit_spd = 6.0
limit_cur = 10.0
limit_torque = 8.0
"""


def test_family_defaults_to_damiao_and_robstride_motors_take_their_models_and_limits():
    assert {m.family for m in MotorTable.default().motors} == {"damiao"}
    from firmware_bridge.robstride.frames import HOST_ID, MODEL_RANGES

    (m,) = MotorTable.from_toml(ROBSTRIDE_MOTOR).motors
    assert m.family == "robstride" and m.ranges == MODEL_RANGES["O3"] and m.master_id == HOST_ID
    assert dict(m.motor_limits) == {"limit_spd": 6.0, "limit_cur": 10.0, "limit_torque": 8.0}


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (('family = "robstride"', 'family = "canopen"'), r"a1\)\.family: unknown motor family 'canopen'"),
        (('model = "O3"', 'model = "DM4310"'), r"a1\)\.model: unknown model 'DM4310'; known: O3"),
        (("limit_torque = 8.0\n", ""), r"a1\)\.limit_torque: missing \(required for a RobStride motor"),
        (("limit_torque = 8.0", "limit_torque = 30.0"), r"a1\)\.limit_torque: must lie in \(0, 17\]"),
        (("limit_spd = 6.0", "limit_spd = 1.0"), r"a1\)\.limit_spd: is below the host rate limit"),
        (("motor_id = 5", "motor_id = 200"), r"a1\)\.motor_id: must lie in \[1, 127\]"),
        (("kd = 1.0", "kd = 6.0"), r"a1\)\.kd: must lie in \[0, 5\]"),
    ],
)
def test_robstride_entries_are_validated(edit, message):
    with pytest.raises(MotorTableError, match=message):
        MotorTable.from_toml(ROBSTRIDE_MOTOR.replace(*edit))


def test_damiao_motor_needs_a_master_id_and_takes_no_robstride_limits():
    with pytest.raises(MotorTableError, match=r"master_id: missing \(required\)"):
        MotorTable.from_toml(DEFAULT.replace("master_id = 0x11\n", "", 1))
    with pytest.raises(MotorTableError, match=r"limit_cur: only a RobStride motor takes it"):
        MotorTable.from_toml(DEFAULT.replace("master_id = 0x11\n", "master_id = 0x11\nlimit_cur = 3.0\n", 1))
