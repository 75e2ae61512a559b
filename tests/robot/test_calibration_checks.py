"""A calibration is checked against itself, its table and the URDF before it is applied.

Each edit below is one a hand could make to a real calibration file (made by `kinrt-edge calibrate` on the virtual
DIYRobot); each contradicts the file's own measured rest or range, and each once drove left_joint3 past the URDF's
[-0.5, 2.7] (true positions 3.40, -1.10 and 2.92 rad)."""

from __future__ import annotations

import re

import pytest
from typer.testing import CliRunner

from firmware_bridge.calibration import Calibration, apply_calibration
from firmware_bridge.errors import CalibrationError
from firmware_bridge.motor_table import MotorTable
from kinrt_edge.cli import app
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.robot.calibration_store import resolve_calibration, robot_table_path

TABLE_PATH = robot_table_path("diyrobot", None)
TABLE = MotorTable.load(TABLE_PATH)
runner = CliRunner()


def edit(text: str, joint: str, field: str, change) -> str:
    """``text`` with one field of one [[joint]] block changed by ``change(old value) -> new value``, as a hand would."""
    blocks = text.split("[[joint]]")
    k = next(i for i, b in enumerate(blocks) if f'joint = "{joint}"' in b)
    pattern = re.compile(rf"^{field} = (.*)$", re.M)
    old = float(pattern.search(blocks[k]).group(1))
    blocks[k] = pattern.sub(f"{field} = {change(old)!r}", blocks[k], count=1)
    return "[[joint]]".join(blocks)


@pytest.fixture
def calibration_file(diyrobot_calibration, tmp_path):
    return diyrobot_calibration.write(tmp_path / "c.toml")


EDITS = [
    # (field, the edit, what the error must say: the value and what was expected)
    ("direction", lambda v: -1, r"left_joint3\.direction: -1.* expected 1"),
    ("scale", lambda v: 2.0, r"left_joint3\.scale: 2(\.0)?\b.* expected 1(\.0)?\b"),
    ("zero_offset", lambda v: v + 0.3, r"left_joint3\.zero_offset: -?\d\.\d+ .*measured_rest .* expected -?\d\.\d+ \+- 0\.01"),
]


@pytest.mark.parametrize(("field", "change", "message"), EDITS, ids=[e[0] for e in EDITS])
def test_a_hand_edited_calibration_is_refused_on_load_and_on_apply(calibration_file, field, change, message):
    edited = calibration_file.with_name(f"edited-{field}.toml")
    edited.write_text(edit(calibration_file.read_text(), "left_joint3", field, change))
    # Loading it for a run (the file, checked against the table) and applying it: the same one error.
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(edited))}: {message}"):
        resolve_calibration(TABLE, "virtual", edited, dry_run=False)
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(edited))}: {message}"):
        apply_calibration(TABLE, Calibration.read(edited))
    # From the command line: one line, no traceback, before the policy (here: a bundle that is not there) is loaded.
    args = ["run", "--robot", "virtual", "--motors", str(TABLE_PATH), "--calibration", str(edited), "--bundle", str(edited.parent / "nb")]
    result = runner.invoke(app, [*args, "--prompt", "x", "--out", str(edited.parent / "runs")])
    text = result.output.replace("\n", "")
    assert result.exit_code == 1 and "Traceback" not in result.output and re.search(message, text), result.output


def test_the_real_calibration_and_one_within_the_tolerance_are_accepted(calibration_file):
    assert resolve_calibration(TABLE, "virtual", calibration_file, dry_run=False) is not None
    nudged = calibration_file.with_name("nudged.toml")
    nudged.write_text(edit(calibration_file.read_text(), "left_joint3", "zero_offset", lambda v: v + 0.004))
    table = apply_calibration(TABLE, resolve_calibration(TABLE, "virtual", nudged, dry_run=False))
    assert table.motor("left_joint3").zero_offset == pytest.approx(Calibration.read(calibration_file).joints[2].zero_offset + 0.004)


def test_a_gripper_whose_scale_or_direction_contradicts_its_measured_travel_is_refused(calibration_file):
    text = calibration_file.read_text()
    for field, change, message in [
        ("scale", lambda v: v * 1.5, r"left_gripper\.scale: .* expected \d+\.\d+"),
        ("direction", lambda v: -int(v), r"left_gripper\.direction: -1 .* expected 1"),
    ]:
        edited = calibration_file.with_name(f"gripper-{field}.toml")
        edited.write_text(edit(text, "left_gripper", field, change))
        with pytest.raises(CalibrationError, match=rf"^{re.escape(str(edited))}: {message}"):
            apply_calibration(TABLE, Calibration.read(edited))


def test_limits_past_the_measured_range_or_the_urdf_are_refused(calibration_file):
    text = calibration_file.read_text()
    # Limits wider than the range the motor was seen moving through (measured_max untouched).
    wide = calibration_file.with_name("wide.toml")
    wide.write_text(edit(text, "left_joint3", "lower", lambda v: v - 0.2))
    with pytest.raises(CalibrationError, match=r"left_joint3\.lower: -0\.\d+ .*measured range .* expected lower >= -0\.\d+"):
        apply_calibration(TABLE, Calibration.read(wide))
    # Consistent with itself (the range seen widened too) but past the URDF's 2.7: refused when loaded for the robot.
    past = calibration_file.with_name("past.toml")
    past.write_text(edit(edit(text, "left_joint3", "upper", lambda v: 2.8), "left_joint3", "measured_max", lambda v: v + 0.2))
    with pytest.raises(
        ConfigError, match=rf"^{re.escape(str(past))}: left_joint3\.upper: 2\.8 rad lies outside the URDF's \[-0\.5, 2\.7\]"
    ):
        resolve_calibration(TABLE, "virtual", past, dry_run=False)
