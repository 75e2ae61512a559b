"""The approach: from wherever the arms stand to the policy's start pose before an episode, and back to rest after.

A policy only knows the poses its demonstrations started from; the DIYRobot, once calibrated, stands at its rest
pose (every joint 0, both hands 0.77 m up, above the workspace box). Before the first chunk, ``run --robot`` moves
the arms there along a synchronized trapezoid in joint space (every joint starts and stops together, at most
``speed_fraction`` of the URDF velocity and of the safety layer's acceleration), checked at plan time through the
safety layer chunk by chunk: the layer must return the path unchanged, or nothing moves. The path is then sent one
target per control period, the cameras read at every tick as during an episode (a stale camera stops it like any
other), and the goal held until every joint is measured within its tolerance of it (`kinrt_edge.core.start_tolerance`).

    plan = plan_approach(robot.read_state(), goal, safety)
    print(plan.describe())
    run_approach(robot, plan)
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinrt_edge.core.errors import ConfigError, SafetyError
from kinrt_edge.core.joint_trapezoid import synchronized_trapezoid
from kinrt_edge.core.joints import GRIPPER_INDICES, JOINT_NAMES, NUM_JOINTS
from kinrt_edge.core.start_tolerance import start_tolerance
from kinrt_edge.safety import SafetyLayer

SPEED_FRACTION = 0.5  # of the URDF velocity and the layer's acceleration: a move nobody asked the policy for
SETTLE_S = 3.0  # how long the goal is held for the motors to reach it
SETTLE_GAIN = 0.3  # of the measured error added to the setpoint offset per control period
MAX_SETTLE_OFFSET = 0.15  # rad the setpoint may stand past the goal to hold a loaded joint there
_CHECK_CHUNK = 50  # targets per safety check (the layer's IK budget is per check)
_GRIPPERS = np.isin(np.arange(NUM_JOINTS), GRIPPER_INDICES)


@dataclass(frozen=True)
class ApproachPlan:
    start: np.ndarray  # (14,) measured, JOINT_NAMES order
    goal: np.ndarray  # (14,)
    targets: np.ndarray  # (n, 14) one per control period, the last one the goal
    dt: float
    what: str  # "start pose (bundle)", "rest pose", ...

    @property
    def duration_s(self) -> float:
        return len(self.targets) * self.dt

    @property
    def peak_speed(self) -> np.ndarray:
        """(14,) the largest step of each joint per second along the path."""
        path = np.vstack([self.start, self.targets])
        return np.abs(np.diff(path, axis=0)).max(axis=0) / self.dt if len(self.targets) else np.zeros(NUM_JOINTS)

    def describe(self, velocity_limit: np.ndarray | None = None) -> str:
        """One line per joint that moves (1 mrad or more): from, to, peak speed (and its share of ``velocity_limit``)."""
        lines = [f"approach to the {self.what}: {len(self.targets)} steps, {self.duration_s:.1f} s"]
        speed = self.peak_speed
        for j in np.flatnonzero(np.abs(self.goal - self.start) > 1e-3):  # not the sensors' noise
            share = "" if velocity_limit is None else f" ({speed[j] / velocity_limit[j]:.0%} of the URDF's)"
            lines.append(f"  {JOINT_NAMES[j]}: {self.start[j]:+.3f} -> {self.goal[j]:+.3f}, peak {speed[j]:.2f}/s{share}")
        return "\n".join(lines)


def load_start_pose(spec: str, bundle_pose: np.ndarray | None, rest: np.ndarray, home: np.ndarray) -> tuple[np.ndarray, str]:
    """``--start-pose bundle|rest|FILE`` -> ((14,) pose, what it is). ``bundle``: the pose the bundle's demonstrations
    start from, recorded in its manifest; a bundle without one (an imported checkpoint) starts at the URDF home pose,
    the pose the sim's episodes start from. ``FILE``: JSON, {joint name: value} for all 14 joints or a list of 14."""
    if spec == "bundle":
        if bundle_pose is not None:
            return np.asarray(bundle_pose, float), "start pose (bundle)"
        return home.copy(), "start pose (URDF home: the bundle records none)"
    if spec == "rest":
        return rest.copy(), "rest pose"
    path = Path(spec)
    if not path.is_file():
        raise ConfigError(f"--start-pose takes 'bundle', 'rest' or a JSON file of the 14 joint positions; {spec!r} is neither")
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ConfigError(f"--start-pose {path}: not readable JSON ({err})") from None
    if isinstance(raw, dict):
        unknown = sorted(set(raw) - set(JOINT_NAMES))
        missing = [n for n in JOINT_NAMES if n not in raw]
        if unknown or missing:
            raise ConfigError(f"--start-pose {path}: needs exactly the 14 joints {list(JOINT_NAMES)}; unknown {unknown}, missing {missing}")
        raw = [raw[n] for n in JOINT_NAMES]
    if not (isinstance(raw, list) and len(raw) == NUM_JOINTS and all(_is_number(x) for x in raw)):
        raise ConfigError(f"--start-pose {path}: give {NUM_JOINTS} finite numbers (a list in JOINT_NAMES order or a mapping)")
    return np.array(raw, float), f"start pose ({path.name})"


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def check_goal(goal: np.ndarray, safety: SafetyLayer, what: str) -> None:
    """A goal must lie inside the margined joint limits and be free of collisions (the workspace box is not asked:
    the rest pose is above it, and the policy's first chunk may start outside it)."""
    outside = np.flatnonzero((goal < safety.lower - 1e-9) | (goal > safety.upper + 1e-9))
    if len(outside):
        j = outside[0]
        raise ConfigError(
            f"the {what} puts {JOINT_NAMES[j]} at {goal[j]:.4f}, outside its limits [{safety.lower[j]:.4f}, {safety.upper[j]:.4f}] "
            "(URDF, less the safety margin); choose another --start-pose"
        )
    colliding, _ = safety.collisions.check(goal)
    if colliding:
        pairs = ", ".join(safety.collisions.colliding_pairs(goal))
        raise ConfigError(f"the {what} is in collision ({pairs}); choose another --start-pose")


def plan_approach(start, goal, safety: SafetyLayer, what: str = "start pose", speed_fraction: float = SPEED_FRACTION) -> ApproachPlan:
    """The synchronized trapezoid from ``start`` to ``goal`` at ``speed_fraction`` of the limits, proven by
    ``safety`` chunk by chunk. SafetyError when the layer would change any of it (a collision on the way)."""
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    check_goal(goal, safety, what)
    v_max, a_max = safety.max_step / safety.dt, safety.max_step_change / safety.dt**2  # the layer's own limits
    # A joint measured a hair past its margined limit (a gripper closed on its stop) is planned from the limit:
    # the first target brings it inside, as the layer brings back any start outside the limits.
    inside = np.clip(start, safety.lower, safety.upper)
    targets = synchronized_trapezoid(inside, goal, speed_fraction * v_max, speed_fraction * a_max, safety.dt)
    plan = ApproachPlan(start, goal, targets, safety.dt, what)
    _prove(plan, safety)
    return plan


def _prove(plan: ApproachPlan, safety: SafetyLayer) -> None:
    """Every target through the safety layer, from the measured start at rest: it must come back unchanged. The
    box the path's hands pass through counts as workspace here (the approach is how a pose above the box reaches
    it); joint limits, speed, acceleration, braking and collisions are the layer's own."""
    if not len(plan.targets):
        return
    ee = np.array([safety.ee_positions(q) for q in np.vstack([plan.start, plan.targets])])  # (n, 2, 3)
    config = dataclasses.replace(
        safety.config,
        workspace_low=tuple(np.minimum(safety.workspace_low, ee.min(axis=(0, 1)) - 1e-6)),
        workspace_high=tuple(np.maximum(safety.workspace_high, ee.max(axis=(0, 1)) + 1e-6)),
    )
    layer = SafetyLayer(1.0 / safety.dt, config, robot=safety.robot)
    previous, step = plan.start, np.zeros(NUM_JOINTS)
    for first in range(0, len(plan.targets), _CHECK_CHUNK):
        chunk = plan.targets[first : first + _CHECK_CHUNK]
        result = layer.check(chunk, previous, step / safety.dt)
        changed = np.abs(result.targets - chunk).max(axis=1) > 1e-9
        if result.rejected or changed.any():
            t = first + int(np.argmax(changed)) if changed.any() else first
            why = "; ".join(f"{i.reason.value} {i.joint or ''} {i.detail}".strip() for i in result.interventions) or "changed"
            raise SafetyError(
                f"the approach to the {plan.what} is not safe at step {t} of {len(plan.targets)} ({why}); "
                "move the arms nearer to it by hand, or choose another --start-pose"
            )
        step = chunk[-1] - (chunk[-2] if len(chunk) > 1 else previous)
        previous = chunk[-1]


def run_approach(robot, plan: ApproachPlan, safety: SafetyLayer, settle_s: float | None = SETTLE_S) -> np.ndarray:
    """Send the plan one target per control period (``send_targets`` paces it), reading the cameras at every
    tick as an episode does; then, unless ``settle_s`` is None, settle on the goal. Return the measured pose.

    Settling: a position-controlled joint under load stands short of its setpoint by load / kp (the DIYRobot's
    elbows sag ~0.05 rad at the start pose). The setpoint is nudged by the measured error, integrated, at most
    ``MAX_SETTLE_OFFSET``, each nudge through the safety layer, until every joint is within tolerance."""
    for target in plan.targets:
        robot.read_images()  # ObservationError when no camera is fresh: the approach stops as an episode would
        robot.send_targets(target)
    if settle_s is None:
        return robot.read_state()
    tolerance = start_tolerance()
    deadline = time.monotonic() + settle_s
    sent, step, offset = plan.goal.copy(), np.zeros(NUM_JOINTS), np.zeros(NUM_JOINTS)
    while True:
        measured = robot.read_state()
        gap = plan.goal - measured
        if np.all(np.abs(gap) <= tolerance):
            return measured
        if time.monotonic() > deadline:
            j = int(np.argmax(np.abs(gap) / tolerance))
            raise SafetyError(
                f"the arms did not reach the {plan.what} within {settle_s:g} s: {JOINT_NAMES[j]} measured at "
                f"{measured[j]:.4f}, goal {plan.goal[j]:.4f} (tolerance {tolerance[j]:g}); a motor may be blocked or "
                "held too softly (its kp in the motor table)"
            )
        offset = np.clip(offset + SETTLE_GAIN * np.where(_GRIPPERS, 0.0, gap), -MAX_SETTLE_OFFSET, MAX_SETTLE_OFFSET)
        checked = safety.check((plan.goal + offset)[None], sent, step / safety.dt)
        robot.read_images()
        robot.send_targets(checked.targets[0])
        step, sent = checked.targets[0] - sent, checked.targets[0]
