"""A bundle's units (kinrt_edge/core/units.py): arm joints degrees <-> radians, a gripper's motor angle <-> finger
travel through the motor table's gripper scale; `export` records them and refuses radians that cannot be radians; the
manifest reads a bundle from before units as radians."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from export.checkpoint import random_checkpoint, save_checkpoint
from export.exporter import resolve_units
from firmware_bridge.motor_table import MotorTable
from kinrt_edge.cli import app
from kinrt_edge.core.errors import BundleError, ConfigError, ExportError
from kinrt_edge.core.joints import GRIPPER_INDICES, JOINT_NAMES
from kinrt_edge.core.manifest import MANIFEST_NAME, Manifest, read_manifest
from kinrt_edge.core.manifest_schema import validate
from kinrt_edge.core.transforms import NormStats
from kinrt_edge.core.units import UnitConversion, radian_problems, with_robot_units

ARM = [i for i in range(len(JOINT_NAMES)) if i not in GRIPPER_INDICES]


def odd_gripper_table() -> MotorTable:
    """The shipped table with a left gripper mounted the other way round and zeroed off centre (as a calibration may
    find it), so that direction, scale and zero offset all show in the conversion."""
    table = MotorTable.default()
    motors = tuple(
        dataclasses.replace(m, direction=-1, scale=40.0, zero_offset=0.3) if m.joint == "left_gripper" else m for m in table.motors
    )
    return dataclasses.replace(table, motors=motors)


def test_degrees_for_arm_joints_and_the_motor_angle_for_a_gripper():
    table = odd_gripper_table()
    conv = UnitConversion.for_table("deg", JOINT_NAMES, table)
    robot = np.linspace(-1.2, 1.2, len(JOINT_NAMES))
    robot[list(GRIPPER_INDICES)] = [0.01, 0.03]  # metres of finger travel
    bundle = conv.to_bundle(robot)
    np.testing.assert_allclose(bundle[ARM], np.degrees(robot[ARM]), rtol=1e-6)
    left, right = GRIPPER_INDICES
    # the motor angle the bridge would command for that travel (motor = direction * scale * joint + zero_offset), in degrees
    motors = {m.joint: m for m in table.motors}
    assert bundle[left] == pytest.approx(math.degrees(motors["left_gripper"].to_motor(0.01)), rel=1e-6)
    assert bundle[left] == pytest.approx(math.degrees(-40.0 * 0.01 + 0.3), rel=1e-6)
    assert bundle[right] == pytest.approx(math.degrees(50.0 * 0.03), rel=1e-6)  # the shipped gripper: 50 motor rad per metre
    # and back, for one vector and for a chunk (..., 14)
    np.testing.assert_allclose(conv.to_robot(bundle), robot, atol=1e-6)
    chunk = np.stack([robot, robot * 0.5])
    np.testing.assert_allclose(conv.to_robot(conv.to_bundle(chunk)), chunk, atol=1e-6)
    assert conv.to_bundle(robot).dtype == np.float32 and conv.to_robot(bundle).dtype == np.float64


def test_radians_are_the_identity_and_a_rad_bundle_runs_unwrapped(tiny_bundle):
    from kinrt_edge.runtime.policy import Policy

    conv = UnitConversion.for_table("rad", JOINT_NAMES, MotorTable.default())
    assert conv.identity
    x = np.linspace(-1, 1, len(JOINT_NAMES))
    np.testing.assert_array_equal(conv.to_robot(conv.to_bundle(x)), x.astype(np.float32))
    policy = Policy.load(tiny_bundle, threads=1)
    assert policy.manifest.units == "rad" and with_robot_units(policy, MotorTable.default()) is policy


def test_a_gripper_the_table_does_not_drive_and_unknown_units_are_refused():
    table = MotorTable.default()
    without = dataclasses.replace(table, motors=tuple(m for m in table.motors if m.joint != "right_gripper"))
    with pytest.raises(ConfigError, match=r"gripper right_gripper is not in the motor table .*motors\.toml"):
        UnitConversion.for_table("deg", JOINT_NAMES, without)
    with pytest.raises(ConfigError, match=r"'mm': choose rad .* or deg"):
        UnitConversion.for_table("mm", JOINT_NAMES, table)


def _degree_checkpoint():
    """A random checkpoint whose statistics are in degrees (its arm joints reach 86 degrees)."""
    ckpt = random_checkpoint("tiny", seed=3)
    deg = lambda s: NormStats(*(np.degrees(v).astype(np.float32) for v in (s.mean, s.std, s.q01, s.q99)))  # noqa: E731
    return ckpt, dataclasses.replace(ckpt, state_stats=deg(ckpt.state_stats), action_stats=deg(ckpt.action_stats))


def test_export_takes_units_from_the_checkpoint_or_the_option_and_refuses_degrees_called_radians():
    rad, deg = _degree_checkpoint()
    assert radian_problems(JOINT_NAMES, {"state": rad.state_stats, "actions": rad.action_stats}) == []
    assert resolve_units(rad, None) == "rad" and resolve_units(deg, "deg") == "deg"
    with pytest.raises(ExportError, match=r"cannot be radians \(state left_joint1 reaches 85\.9.*beyond 2 pi\).*pass --units deg"):
        resolve_units(deg, None)
    with pytest.raises(ExportError, match="cannot be radians"):
        resolve_units(deg, "rad")
    recorded = dataclasses.replace(deg, extra={**deg.extra, "units": "deg"})  # a checkpoint whose metadata says it
    assert resolve_units(recorded, None) == "deg"
    with pytest.raises(ExportError, match="metadata says its state and actions are in deg; drop --units"):
        resolve_units(recorded, "rad")
    with pytest.raises(ExportError, match=r"--units 'mm': choose rad or deg"):
        resolve_units(rad, "mm")


def test_the_export_command_refuses_degree_statistics_declared_as_radians(tmp_path):
    _, deg = _degree_checkpoint()
    save_checkpoint(deg, tmp_path / "deg.pt")
    result = CliRunner().invoke(app, ["export", str(tmp_path / "deg.pt"), "-o", str(tmp_path / "bundle")])
    assert result.exit_code != 0 and "Traceback" not in result.output
    assert "cannot be radians" in result.output and "--units deg" in result.output
    assert not (tmp_path / "bundle").exists()


def test_a_manifest_from_before_units_reads_as_radians_and_the_schema_takes_both(tiny_bundle, tmp_path):
    data = json.loads((tiny_bundle / MANIFEST_NAME).read_text())
    assert data["units"] == "rad"
    older = {k: v for k, v in data.items() if k != "units"}  # a bundle exported before the key
    validate(older)
    validate(dict(data, units="deg"))
    m = Manifest.from_dict(older)
    assert m.units is None and m.state_units == "rad" and m.contract_digest() == Manifest.from_dict(data).contract_digest()
    # degrees are part of what the graphs were exported for: a rad bundle's manifest edited to deg no longer matches
    assert Manifest.from_dict(dict(data, units="deg")).contract_digest() != m.contract_digest()
    folder = tmp_path / "older"
    folder.mkdir()
    (folder / MANIFEST_NAME).write_text(json.dumps(older))
    assert read_manifest(folder).state_units == "rad"


def test_unknown_units_are_refused_by_the_schema_and_the_reader(tiny_bundle, tmp_path):
    import jsonschema

    data = dict(json.loads((tiny_bundle / MANIFEST_NAME).read_text()), units="mm")
    with pytest.raises(jsonschema.ValidationError):
        validate(data)
    (tmp_path / MANIFEST_NAME).write_text(json.dumps(data))
    with pytest.raises(BundleError, match=r"units 'mm' is not one of rad, deg"):
        read_manifest(tmp_path)


def test_a_bundles_start_pose_is_read_in_its_units(tiny_bundle):
    """`start_pose` is recorded in the bundle's units (as its statistics): a degree bundle's reaches the robot in
    radians, its grippers' motor degrees as metres of travel through the table."""
    from kinrt_edge.robot.run import resolve_start_pose
    from kinrt_edge.safety import SafetyLayer

    table, safety = MotorTable.default(), SafetyLayer(20.0)
    home = safety.robot.home
    rad = dataclasses.replace(read_manifest(tiny_bundle), start_pose=tuple(home))
    deg = dataclasses.replace(rad, units="deg", start_pose=tuple(UnitConversion.for_table("deg", rad.joint_names, table).to_bundle(home)))
    for manifest in (rad, deg):
        pose, what = resolve_start_pose("bundle", manifest, table, safety)
        assert what == "start pose (bundle)"
        np.testing.assert_allclose(pose, home, atol=1e-5)
    assert np.abs(np.array(deg.start_pose) - home).max() > 1.0  # degrees, not radians, in the manifest
