"""A checkpoint runs in the units it was trained in: a degree-unit twin of a bundle (the same weights, its statistics
in degrees with each gripper as its motor angle, exported with units "deg") drives the virtual robot to the same
setpoints as the radian bundle.

The virtual motors integrate in wall time, so two runs never see the same states (the same bundle run twice differs
by a tenth of a radian). One run therefore asks both bundles every observation: the twin, behind the robot's unit
boundary exactly as `run --robot` loads it (``with_robot_units`` with the motor table), drives the virtual robot; the
radian bundle answers the same observation, and the safety layer makes both chunks safe from the same command.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from typer.testing import CliRunner

from export.checkpoint import random_checkpoint
from export.exporter import export_bundle
from kinrt_edge.cli import app
from kinrt_edge.core.joints import GRIPPER_INDICES, JOINT_NAMES
from kinrt_edge.core.manifest import read_manifest
from kinrt_edge.core.transforms import EPS, NormStats
from kinrt_edge.core.units import UnitConversion, with_robot_units
from kinrt_edge.robot.approach import plan_approach, run_approach
from kinrt_edge.robot.calibration_store import robot_table_path
from kinrt_edge.robot.can_robot import CanRobot
from kinrt_edge.robot.run import load_robot_table
from kinrt_edge.runtime.chunk_execution import ChunkExecution
from kinrt_edge.runtime.executor import ChunkExecutor
from kinrt_edge.runtime.policy import Policy
from kinrt_edge.safety.layer import SafetyLayer

HZ = 20.0
TOLERANCE = 1e-4  # rad: arm joints, and each gripper's motor angle


def in_degrees(stats: NormStats, conv: UnitConversion, positions: np.ndarray) -> NormStats:
    """``stats`` of robot-unit vectors as the same vectors in ``conv``'s units: ``positions`` (14,) marks the joints
    whose values are positions (a gripper's offset applies); the others are deltas (only the factor). The spreads
    keep the normalization's EPS: ``std + EPS`` scales by the factor, so both bundles normalize to the same numbers."""
    f, o = conv.factor, np.where(positions, conv.offset, 0.0)
    as32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    spread = lambda w: f * (np.asarray(w, np.float64) + EPS) - EPS  # noqa: E731
    q01 = f * stats.q01 + o
    return NormStats(as32(f * stats.mean + o), as32(spread(stats.std)), as32(q01), as32(q01 + spread(stats.q99 - stats.q01)))


@pytest.fixture(scope="module")
def table():
    return load_robot_table(robot_table_path("virtual", None))  # the virtual robot's: the shipped Damiao table


@pytest.fixture(scope="module")
def twins(tmp_path_factory, table):
    """(radian bundle, degree twin): one random checkpoint exported twice, the second with converted statistics."""
    root = tmp_path_factory.mktemp("twins")
    ckpt = random_checkpoint("tiny", seed=0)
    conv = UnitConversion.for_table("deg", ckpt.joint_names, table)
    assert (conv.factor > 0).all()  # a mirrored joint would swap q01 and q99: the twin would need mirrored weights
    deg = dataclasses.replace(
        ckpt,
        state_stats=in_degrees(ckpt.state_stats, conv, np.ones(len(JOINT_NAMES), bool)),
        action_stats=in_degrees(ckpt.action_stats, conv, ~np.asarray(ckpt.delta_mask)),
    )
    export_bundle(ckpt, root / "rad", parity_count=1, merged=False)
    export_bundle(deg, root / "deg", parity_count=1, merged=False, units="deg")  # the real exporter seals units and stats
    return root / "rad", root / "deg"


class BothBundles:
    """The twin drives; the radian bundle answers the same observation (images, state, committed actions, seed)."""

    def __init__(self, twin, radian):
        self.twin, self.radian = twin, radian
        self.manifest, self.max_delay = twin.manifest, twin.max_delay
        self.radian_actions: np.ndarray | None = None

    def infer(self, images, prompt, state, seed=None, **extra):
        self.radian_actions = self.radian.infer(images, prompt, state, seed=seed, **extra).actions
        return self.twin.infer(images, prompt, state, seed=seed, **extra)


class SameStart(SafetyLayer):
    """The real safety layer; each policy chunk's radian answer is made safe from the same command as the twin's."""

    def __init__(self, control_hz: float, both: BothBundles):
        super().__init__(control_hz)
        self.both, self.pairs = both, []

    def check(self, chunk, start, start_velocity=None):
        result = super().check(chunk, start, start_velocity)
        radian, self.both.radian_actions = self.both.radian_actions, None
        if radian is not None:  # a policy chunk (the approach's checks come without one)
            radian = np.asarray(radian, np.float64)[len(radian) - len(chunk) :]  # the executor checks raw[skip:]
            self.pairs.append((chunk, radian, result, super().check(radian, start, start_velocity)))
        return result


def joint_units(x) -> np.ndarray:
    return np.asarray(x, np.float64)  # what the bridge is sent: rad, a gripper's finger travel in metres


def motor_radians(x: np.ndarray, table) -> np.ndarray:
    """(..., 14) joint targets as the motors get them (rad): a gripper's metres through its scale."""
    scale = np.array([{m.joint: m for m in table.motors}[name].scale for name in JOINT_NAMES])
    return np.asarray(x, np.float64) * scale


def test_the_twin_records_degrees_and_shares_the_weights(twins):
    rad, deg = (read_manifest(b) for b in twins)
    assert (rad.units, deg.units) == ("rad", "deg") and rad.contract_digest() != deg.contract_digest()
    widened = lambda f: (f - 1) * EPS  # noqa: E731  (the normalization's EPS, scaled with the spread: in_degrees)
    assert deg.state_stats.q99[0] == pytest.approx(np.degrees(rad.state_stats.q99[0]) + widened(np.degrees(1)), rel=1e-6)
    left = GRIPPER_INDICES[0]
    motor_degrees = np.degrees(50.0)  # the shipped table's gripper scale, rad of motor per m of travel
    assert deg.state_stats.q99[left] == pytest.approx(motor_degrees * rad.state_stats.q99[left] + widened(motor_degrees), rel=1e-6)
    # the expert graphs hold the same weights (the prefix graph differs only in the sealed digest)
    for name in (n for n in rad.files if n.startswith("expert")):
        assert (twins[0] / name).read_bytes() == (twins[1] / name).read_bytes(), name


def test_a_degree_twin_drives_the_virtual_robot_to_the_radian_bundles_setpoints(twins, table):
    twin = with_robot_units(Policy.load(twins[1], threads=1), table)  # as run_robot loads a bundle
    assert twin.manifest.units == "deg" and not np.allclose(twin.manifest.state_stats.mean, twin.state_stats.mean)
    both = BothBundles(twin, Policy.load(twins[0], threads=1))
    safety = SameStart(HZ, both)
    robot = CanRobot.open("virtual", motors=table, control_hz=HZ, image_size=twin.manifest.image_size)
    try:
        # from rest (above the workspace box) to the URDF home pose, where the policy's chunks are accepted
        run_approach(robot, plan_approach(robot.read_state(), safety.robot.home, safety, "URDF home"), safety)
        robot.take_trace()
        with ChunkExecutor(
            both, robot, safety, control_hz=HZ, chunks=ChunkExecution(actions_per_chunk=10, crossfade=0), max_rejected_chunks=None
        ) as executor:
            stats = executor.run_episode("press the button", 60, seed=0)
        sent = robot.take_trace()["targets"]
    finally:
        robot.close("end of test")
    assert stats.chunks >= 4 and len(safety.pairs) >= stats.chunks and len(sent) == 60  # the last may be inferred, never run
    arms = [i for i in range(len(JOINT_NAMES)) if i not in GRIPPER_INDICES]
    assert (np.ptp(sent[:, arms], axis=0) > 1e-3).all(), "every arm joint's setpoint moves"
    raw = max(np.abs(joint_units(t) - joint_units(r)).max() for t, r, _, _ in safety.pairs)
    setpoints = max(np.abs(joint_units(t.targets) - joint_units(r.targets)).max() for _, _, t, r in safety.pairs)
    grippers = max(
        np.abs(motor_radians(t.targets, table) - motor_radians(r.targets, table))[:, list(GRIPPER_INDICES)].max()
        for _, _, t, r in safety.pairs
    )
    print(
        f"degree twin vs radian bundle over {len(safety.pairs)} chunks: policy actions {raw:.2e}, setpoints {setpoints:.2e} "
        f"(rad; grippers m), gripper motor angles {grippers:.2e} motor rad"
    )
    assert all(t.rejected == r.rejected for _, _, t, r in safety.pairs)
    assert raw < TOLERANCE and setpoints < TOLERANCE and grippers < TOLERANCE


def test_run_robot_takes_a_degree_bundle(twins, tmp_path):
    """`kinrt-edge run --robot virtual` of the twin: its state fed in degrees, its actions read back as radians (a
    57x misreading would put every chunk outside the limits and the run would not move)."""
    out = tmp_path / "runs"
    args = ["run", "--robot", "virtual", "--bundle", twins[1], "--prompt", "press the button", "--max-steps", "30"]
    result = CliRunner().invoke(app, [*map(str, args), "--actions-per-chunk", "10", "--threads", "1", "--out", str(out)])
    assert result.exit_code == 0, result.output
    trace = np.load(out / "robot_episode0.npz")
    arms = [i for i in range(len(JOINT_NAMES)) if i not in GRIPPER_INDICES]
    assert len(trace["targets"]) == 30 and (np.ptp(trace["targets"][:, arms], axis=0) > 1e-3).all()
