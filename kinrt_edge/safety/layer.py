"""The safety layer: every target of a chunk is checked before it is sent; what passes is safe by construction.

Guarantees on what :meth:`SafetyLayer.check` returns, from ``start`` moving at ``start_velocity`` on
(the bounds of :mod:`kinrt_edge.safety.bounds`; tested with hypothesis in tests/test_safety_bounds.py):

* every joint inside its URDF limits shrunk by ``position_margin`` (grippers inside their range); a
  joint whose start is outside them comes back in and is never further out than its start, nor
  outside the URDF;
* every step, the one from the start to the first target included, no faster than ``v_max * dt``;
* every change of step no larger than ``a_max * dt^2``, the first one against ``start_velocity * dt``;
* after every step the joint can still stop inside its limits at ``a_max`` (so the next chunk, which
  the executor starts from these targets, always has a bounded continuation);
* both end effectors inside the workspace box, or, for an end effector that starts outside it, never further
  out than its start along any axis (the box is a goal, not a wall: a robot standing outside it, at its rest
  pose above the table, may move toward it; holding the start is always inside the check's bounds);
* no self or table collision closer than ``collision_margin`` (coal).

A final verification proves the position, velocity, acceleration and braking bounds on every result
that is not a rejection (workspace and collisions are checked target by target); a broken bound is a
rejection (BOUND_VIOLATED), never a chunk. A rejected chunk holds the start (clipped into the URDF):
the robot stops where it is; that hold is the one result the acceleration bound does not cover.

The start:

* ``start``/``start_velocity`` of the wrong shape or not finite: SafetyError.
* ``start_velocity`` beyond ``v_max`` (velocity_scale x the URDF's): clipped to it, START_VELOCITY_CLIPPED
  recorded; the bounds then hold against the clipped velocity.
* A current motion that cannot stop inside the limits at ``a_max`` (e.g. at v_max 0.05 rad from a
  limit): rejected (CANNOT_STOP). Braking harder would break the acceleration bound, braking at a_max
  would leave the limits; the layer never produces such a state itself (the braking bound above), so
  only a start that did not come from it can be in one.
* A start outside the margined limits: START_OUTSIDE_LIMITS recorded, the chunk moves back in at
  bounded velocity and acceleration. Outside the URDF, only if one bounded step gets it back inside
  (sensor noise at a stop); otherwise rejected (START_OUTSIDE_LIMITS): no target outside the URDF.

How a chunk is repaired (the default, ``large_violation="project"``):

1. NaN/inf anywhere -> reject; a start that cannot stop -> reject.
2. A target a little past a limit (up to ``clamp_tolerance``) is clamped; one
   far past it is projected with PlaCo IK: the configuration inside the limits
   nearest to the end-effector poses the target asked for (clamped once the IK
   budget is spent). Grippers are always clamped into their range.
3. Target by target, from the start: the step is limited in velocity and
   acceleration, with braking bounds so that the arm can still stop before
   each limit (hard) and on the wanted target (no overshoot).
4. Each resulting target is checked for workspace and collisions; an unsafe
   one is projected by PlaCo IK from the previous (safe) target, with
   velocity limits and collision avoidance on, toward the requested poses
   pulled into the workspace box, and the result kept inside the step bounds
   of 3. If that is unsafe, or the check has used its IK budget (``max_collision_projections``,
   ``max_plain_projections``: this bounds the check's time), the joints brake as hard as
   the bounds allow; if even that is unsafe, they brake to rest at a_max from up
   to 8 targets earlier, on safe targets only, and hold; failing that -> reject.
5. The final verification of every bound; anything broken -> reject.

``large_violation="clamp"`` never calls IK for joint limits;
``large_violation="reject"`` rejects any chunk that needs more than a clamp.
A reject returns the chunk "hold the start" and a REJECTED intervention.
Every intervention comes back in the result and is logged.

The layer owns Pinocchio/PlaCo state: use one layer per thread.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from kinrt_edge.core.errors import SafetyError
from kinrt_edge.core.joints import GRIPPER_INDICES, JOINT_NAMES, NUM_JOINTS
from kinrt_edge.safety.bounds import TOL as _TOL
from kinrt_edge.safety.bounds import MotionBounds
from kinrt_edge.safety.collision import CollisionChecker
from kinrt_edge.safety.ik import BimanualIK
from kinrt_edge.safety.interventions import Intervention, Reason, count_by_reason
from kinrt_edge.safety.robot_model import EE_FRAMES, SIDES, RobotModel, load_robot_model

log = logging.getLogger("kinrt_edge.safety")

_ARM = np.array([i not in GRIPPER_INDICES for i in range(NUM_JOINTS)])
_GRIPPERS = list(GRIPPER_INDICES)
_BACKTRACK = 8  # targets back from an unrepairable one where braking to rest may start (each try: <= 6 checks)


@dataclass(frozen=True)
class SafetyConfig:
    position_margin: float = 0.02  # rad kept clear of each arm joint's URDF limit
    clamp_tolerance: float = 0.10  # rad past the (margined) limit still fixed by clamping
    large_violation: Literal["project", "clamp", "reject"] = "project"
    velocity_scale: float = 1.0  # fraction of the URDF velocity limits allowed
    acceleration_scale: float = 1.0  # fraction of robot_model's acceleration limits allowed
    workspace_low: tuple[float, float, float] = (-0.10, -0.65, 0.01)  # m, world frame: box for both ee frames
    workspace_high: tuple[float, float, float] = (0.65, 0.65, 0.60)
    collision_margin: float = 0.003  # m: geometries closer than this count as colliding
    # IK budgets per check, which bound its time: collision-avoiding solves (the costly kind; past the budget: brake,
    # stop short or reject) and plain ones (cheap: far-past-limit targets, past the budget clamped; workspace repairs,
    # braked). The check's time per chunk: BENCHMARKS.md.
    max_collision_projections: int = 4
    max_plain_projections: int = 24

    def __post_init__(self):
        if self.large_violation not in ("project", "clamp", "reject"):
            raise SafetyError(f"large_violation must be 'project', 'clamp' or 'reject', not {self.large_violation!r}")
        if not (0 < self.velocity_scale <= 1 and 0 < self.acceleration_scale <= 1):
            raise SafetyError("velocity_scale and acceleration_scale must be in (0, 1]: the URDF limits are the most")
        if np.any(np.asarray(self.workspace_low) >= np.asarray(self.workspace_high)):
            raise SafetyError(f"workspace box is empty: low {self.workspace_low} must be below high {self.workspace_high}")
        for name in ("max_collision_projections", "max_plain_projections"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 0):
                raise SafetyError(f"{name} must be a whole number >= 0, not {value!r}")


@dataclass
class SafetyResult:
    targets: np.ndarray  # (H, 14) what may be sent, in JOINT_NAMES order
    interventions: list[Intervention] = field(default_factory=list)
    rejected: bool = False
    elapsed_ms: float = 0.0

    def counts(self) -> dict[str, int]:
        return count_by_reason(self.interventions)


class SafetyLayer:
    """``last_check_ik_solves``: PlaCo solves the last check ran, {"collision": n, "plain": n}, within the
    config's ``max_collision_projections`` and ``max_plain_projections``."""

    def __init__(self, control_hz: float, config: SafetyConfig | None = None, robot: RobotModel | None = None):
        if not control_hz > 0:
            raise SafetyError(f"control rate must be positive, got {control_hz}")
        self.config = config or SafetyConfig()
        self.robot = robot or load_robot_model()
        self.dt = 1.0 / control_hz
        cfg, r = self.config, self.robot
        margin = np.where(_ARM, cfg.position_margin, 0.0)
        self.bounds = MotionBounds(
            names=JOINT_NAMES,
            lower=r.lower + margin,
            upper=r.upper - margin,
            urdf_lower=r.lower,
            urdf_upper=r.upper,
            max_step=cfg.velocity_scale * r.velocity * self.dt,
            max_step_change=cfg.acceleration_scale * r.acceleration * self.dt**2,
        )
        self.lower, self.upper = self.bounds.lower, self.bounds.upper  # (14,)
        self.max_step = self.bounds.max_step  # (14,) per control period
        self.max_step_change = self.bounds.max_step_change
        self.workspace_low = np.asarray(cfg.workspace_low, float)
        self.workspace_high = np.asarray(cfg.workspace_high, float)
        self.collisions = CollisionChecker(r, cfg.collision_margin)
        self._data = r.model.createData()
        self._ik: BimanualIK | None = None
        self._ik_avoiding: BimanualIK | None = None
        self.totals: dict[str, int] = {}
        self.last_check_ik_solves = {"collision": 0, "plain": 0}

    # ------------------------------------------------------------------ public
    def check(self, chunk: np.ndarray, start: np.ndarray, start_velocity: np.ndarray | None = None) -> SafetyResult:
        """Make ``chunk`` (H, 14) safe to send after ``start``, the last command sent (or the measured pose).

        ``start_velocity`` (14,): the speed of the last command step (units/s), zero when at rest.
        """
        t0 = time.perf_counter()
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2 or chunk.shape[1] != NUM_JOINTS or len(chunk) == 0:
            raise SafetyError(f"an action chunk must be (H, {NUM_JOINTS}) joint targets, got shape {chunk.shape}")
        start = self._vector(start, "start")
        velocity = np.zeros(NUM_JOINTS) if start_velocity is None else self._vector(start_velocity, "start_velocity")
        self.last_check_ik_solves = {"collision": 0, "plain": 0}
        interventions: list[Intervention] = []
        start_step = self._start_step(velocity, interventions)
        box = self.bounds.box(start)
        self._set_workspace(start)
        self._note_start_outside(start, interventions)
        if not np.isfinite(chunk).all():
            steps = np.flatnonzero(~np.isfinite(chunk).all(axis=1))
            joints = sorted({JOINT_NAMES[j] for j in np.flatnonzero(~np.isfinite(chunk).all(axis=0))}, key=JOINT_NAMES.index)
            detail = f"NaN/inf in targets {steps.tolist()} of {', '.join(joints)}"
            result = self._reject(chunk, start, interventions, Reason.NON_FINITE, detail)
        else:
            result = self._repair(chunk, start, start_step, box, interventions)
        result.elapsed_ms = (time.perf_counter() - t0) * 1e3
        self._log(result)
        return result

    def verify(self, targets: np.ndarray, start: np.ndarray, start_velocity: np.ndarray) -> str:
        """The first position/velocity/acceleration/braking bound ``targets`` break after ``start`` moving at
        ``start_velocity`` (units/s), named; "" when they keep them all. Run by :meth:`check` on every result."""
        start = self._vector(start, "start")
        step = np.clip(self._vector(start_velocity, "start_velocity") * self.dt, -self.max_step, self.max_step)
        return self.bounds.violation(np.asarray(targets, dtype=np.float64), start, step, *self.bounds.box(start))

    def is_safe_configuration(self, q: np.ndarray) -> bool:
        """Inside the margined limits, ee frames in the (configured, never widened) workspace, no collision."""
        q = np.asarray(q, dtype=np.float64)
        inside = bool(np.all(q >= self.lower - _TOL) and np.all(q <= self.upper + _TOL))
        collides, ee = self.collisions.check(q)
        return inside and not collides and bool(np.all(ee >= self.workspace_low - _TOL) and np.all(ee <= self.workspace_high + _TOL))

    def ee_positions(self, q: np.ndarray) -> np.ndarray:
        return self.robot.ee_positions(q, self._data)

    # ------------------------------------------------------------------ the start
    def _start_step(self, velocity: np.ndarray, interventions: list[Intervention]) -> np.ndarray:
        """The last command step, start_velocity * dt, clipped to v_max * dt (a speed the joint cannot have)."""
        step = velocity * self.dt
        clipped = np.clip(step, -self.max_step, self.max_step)
        for j in np.flatnonzero(np.abs(step) > self.max_step + _TOL):  # float noise on a speed the layer sent is no news
            interventions.append(
                Intervention(0, JOINT_NAMES[j], Reason.START_VELOCITY_CLIPPED, float(velocity[j]), float(clipped[j] / self.dt))
            )
        return clipped

    def _note_start_outside(self, start: np.ndarray, interventions: list[Intervention]) -> None:
        nearest = np.clip(start, self.lower, self.upper)
        for j in np.flatnonzero(np.abs(nearest - start) > _TOL):
            interventions.append(Intervention(0, JOINT_NAMES[j], Reason.START_OUTSIDE_LIMITS, float(start[j]), float(nearest[j])))

    def _start_problem(self, start: np.ndarray, start_step: np.ndarray, box) -> tuple[Reason, str] | None:
        """Why no first step keeps every bound (the joint cannot stop, or come back inside the URDF), or None."""
        low, high = self.bounds.step_range(start, start_step, *box)
        stuck = np.flatnonzero(low > high + _TOL)
        if len(stuck) == 0:
            return None
        lo, hi = box
        outside = [j for j in stuck if not lo[j] - _TOL <= start[j] <= hi[j] + _TOL]
        if outside:
            parts = [f"{JOINT_NAMES[j]} at {start[j]:.4f} outside [{lo[j]:.4f}, {hi[j]:.4f}]" for j in outside]
            detail = "start outside the URDF limits, too far for one bounded step back: " + "; ".join(parts)
            return Reason.START_OUTSIDE_LIMITS, detail + " (calibration or URDF mismatch?)"
        stop = self.bounds.stopping_distance(start_step)  # still to go from the start, braking at a_max
        room = np.where(start_step > 0, hi - start, start - lo)
        parts = [
            f"{JOINT_NAMES[j]} moving at {start_step[j] / self.dt:+.3g}/s needs {stop[j]:.3g} to stop, has {room[j]:.3g}" for j in stuck
        ]
        return Reason.CANNOT_STOP, "the current motion cannot stop inside the limits at a_max: " + "; ".join(parts)

    # ------------------------------------------------------------------ steps
    def _repair(self, chunk, start, start_step, box, interventions: list[Intervention]) -> SafetyResult:
        problem = self._start_problem(start, start_step, box)
        if problem:
            return self._reject(chunk, start, interventions, *problem)
        wanted = self._fix_positions(chunk, interventions)
        if isinstance(wanted, str):
            return self._reject(chunk, start, interventions, Reason.REJECTED, wanted)
        unsafe_from = 0
        if not self.bounds.violation(wanted, start, start_step, *box):  # the common case: nothing to filter
            unsafe_from = next((t for t, q in enumerate(wanted) if not self._target_safe(q)), len(wanted))
        out = wanted
        if unsafe_from < len(wanted):
            out = self._filter(wanted, start, start_step, box, unsafe_from, interventions)
            if isinstance(out, str):
                return self._reject(chunk, start, interventions, Reason.REJECTED, out)
        problem = self.bounds.violation(out, start, start_step, *box)  # the proof, on what is returned
        if problem:
            return self._reject(chunk, start, interventions, Reason.BOUND_VIOLATED, problem)
        return SafetyResult(out, interventions)

    def _filter(self, wanted, start, start_step, box, first, interventions) -> np.ndarray | str:
        """Target by target from ``first`` (the ones before keep every bound already): limit the motion,
        check the target, project it (or brake) when unsafe. A str: why no safe chunk was found."""
        out = wanted.copy()
        path = np.vstack([start - start_step, start, out[:first]])  # what was sent before ``first``
        previous, step = path[-1], path[-1] - path[-2]
        # The chunk's own speed at each target (at the first: its speed going on), for braking onto it.
        pace = np.diff(wanted, axis=0, prepend=wanted[:1] - (wanted[1:2] - wanted[:1] if len(wanted) > 1 else 0))
        for t in range(first, len(wanted)):
            low, high = self.bounds.step_range(previous, step, *box)
            if np.any(low > high + _TOL):  # cannot happen from a state that can stop; never guess
                j = int(np.argmax(low - high))
                return f"target {t}: no step keeps {JOINT_NAMES[j]}'s bounds (range [{low[j]:.4f}, {high[j]:.4f}] is empty)"
            high = np.maximum(high, low)
            target = self._limit_motion(t, wanted[t], pace[t], previous, low, high, box, interventions)
            if not self._target_safe(target):
                repaired = self._project_unsafe(t, target, wanted[t], previous, low, high, interventions)
                if repaired is None:
                    stopped = self._stop_short(out, start, start_step, box, t, target, interventions)
                    if stopped is None:
                        return f"no safe target: {self._unsafe_detail(t, target)}, with no repair or stop short of it"
                    return stopped
                target = repaired
            step = target - previous
            out[t] = previous = target
        return out

    def _stop_short(self, out, start, start_step, box, t, target, interventions) -> np.ndarray | None:
        """Target ``t`` has no safe repair: brake to rest at a_max from a few steps earlier, on safe targets
        only, and hold there (a bounded stop short of the obstacle, rather than a rejection's dead stop)."""
        unsafe = "collision" if self.collisions.collides(target) else "workspace"
        path = np.vstack([start - start_step, start, out[:t]])  # path[k + 2] is target k; k = -1 the start
        for k in range(t - 1, max(-2, t - 1 - _BACKTRACK), -1):
            previous, step = path[k + 2], path[k + 2] - path[k + 1]
            tail = []
            while np.any(step != 0.0) and len(tail) < len(out) - k - 1:
                low, high = self.bounds.step_range(previous, step, *box)
                step = np.clip(0.0, low, np.maximum(high, low))  # the hardest braking the bounds allow
                previous = previous + step
                tail.append(previous)
            # Every target of the stop must be safe, and so the pose it holds (the start was never checked).
            if all(self._target_safe(q) for q in tail) and (tail or self._target_safe(previous)):
                stopped = out.copy()
                stopped[k + 1 :] = previous
                if tail:
                    stopped[k + 1 : k + 1 + len(tail)] = tail
                reason = Reason.COLLISION_PROJECTED if unsafe == "collision" else Reason.WORKSPACE_PROJECTED
                interventions.append(Intervention(k + 1, None, reason, detail=f"stopped short: no safe repair of target {t} ({unsafe})"))
                return stopped
        return None

    def _fix_positions(self, chunk: np.ndarray, interventions: list[Intervention]) -> np.ndarray | str:
        """Clamp small limit violations, project (or refuse: a str saying why) large ones. Vectorized over the chunk."""
        excess = np.maximum(self.lower - chunk, chunk - self.upper)  # (H, 14) > 0 where outside
        if not np.any(excess > 0):
            return chunk.copy()
        large = (excess > self.config.clamp_tolerance) & _ARM  # grippers are only ever clamped
        if np.any(large) and self.config.large_violation == "reject":
            t, j = np.unravel_index(int(np.argmax(np.where(large, excess, -np.inf))), excess.shape)
            return (
                f"target {t}: {JOINT_NAMES[j]} {chunk[t, j]:.4f} is {excess[t, j]:.4f} past its limits "
                f"[{self.lower[j]:.4f}, {self.upper[j]:.4f}], more than the {self.config.clamp_tolerance:g} clamped"
            )
        out = np.clip(chunk, self.lower, self.upper)
        for t, j in zip(*np.nonzero((excess > 0) & ~large.any(axis=1, keepdims=True))):
            interventions.append(Intervention(int(t), JOINT_NAMES[j], Reason.POSITION_CLAMPED, float(chunk[t, j]), float(out[t, j])))
        for t in np.flatnonzero(large.any(axis=1)):
            projected = None
            if self.config.large_violation == "project" and self._budget_left(avoid=False):
                poses = self.robot.ee_poses(chunk[t], self._data)  # where the policy wanted the grippers
                projected = self._solve_ik(out[t], poses, dt=None, avoid=False, iterations=12)
            if projected is not None:
                projected[_GRIPPERS] = out[t, _GRIPPERS]
                out[t] = np.clip(projected, self.lower, self.upper)
            reason = Reason.POSITION_PROJECTED if projected is not None else Reason.POSITION_CLAMPED
            for j in np.flatnonzero((excess[t] > 0) | (np.abs(out[t] - chunk[t]) > 1e-9)):
                interventions.append(Intervention(int(t), JOINT_NAMES[j], reason, float(chunk[t, j]), float(out[t, j])))
        return out

    def _limit_motion(self, t, wanted, pace, previous, low, high, box, interventions: list[Intervention]) -> np.ndarray:
        """One step toward ``wanted`` (which itself moves by ``pace`` per step) inside the step range
        [low, high] (velocity, acceleration and braking bounds), without overshooting it."""
        braking = self.bounds.braking_step
        desired = wanted - previous
        # Close the gap to the wanted path no faster than one can stop on it (no overshoot when catching up),
        # within the bounds: relative to the path's own pace, so following it exactly is never slowed.
        high = np.where(desired > 0, np.minimum(high, np.maximum(low, pace + braking(desired))), high)
        low = np.where(desired < 0, np.maximum(low, np.minimum(high, pace - braking(-desired))), low)
        moved = np.clip(desired, low, high)
        target = np.clip(previous + moved, *box)  # a no-op but for float rounding: the range keeps it inside
        for j in np.flatnonzero(np.abs(moved - desired) > 1e-12):
            too_fast = abs(desired[j]) > self.max_step[j]
            interventions.append(
                Intervention(
                    t,
                    JOINT_NAMES[j],
                    Reason.VELOCITY_LIMITED if too_fast else Reason.ACCELERATION_LIMITED,
                    float(wanted[j]),
                    float(target[j]),
                )
            )
        return target

    def _project_unsafe(self, t, target, wanted, previous, low, high, interventions: list[Intervention]) -> np.ndarray | None:
        """IK from the previous safe target toward the wanted poses, kept in the box and out of collision and
        inside the step range; failing that (or out of IK budget), the hardest braking the range allows."""
        colliding, ee = self.collisions.check(target)
        fixed, how, pairs = None, "braked", ""
        if self._budget_left(avoid=colliding):
            if colliding:  # named only where IK runs: listing them is too costly for every braked target
                pairs = ": " + ", ".join(self.collisions.colliding_pairs(target))
            poses = self.robot.ee_poses(wanted, self._data)
            poses[:, :3, 3] = np.clip(poses[:, :3, 3], self.workspace_low, self.workspace_high)
            projected = self._solve_ik(previous, poses, dt=self.dt, avoid=colliding, iterations=4)
            if projected is not None:
                projected[_GRIPPERS] = target[_GRIPPERS]
                projected = previous + np.clip(projected - previous, low, high)  # IK bounds the velocity only
                if self._target_safe(projected):
                    fixed, how = projected, "projected"
        if fixed is None:
            fixed = previous + np.clip(0.0, low, high)  # slow down as hard as the bounds allow
            if not self._target_safe(fixed):
                return None
        if colliding:
            interventions.append(Intervention(t, None, Reason.COLLISION_PROJECTED, detail=how + pairs))
        after = self.ee_positions(fixed)
        for k, frame in enumerate(EE_FRAMES):
            if not self._inside_box(ee[k], k):
                interventions.append(Intervention(t, frame, Reason.WORKSPACE_PROJECTED, tuple(ee[k]), tuple(after[k]), detail=how))
        return fixed

    # ------------------------------------------------------------------ helpers
    def _reject(self, chunk, start, interventions, reason: Reason, detail: str) -> SafetyResult:
        interventions.append(Intervention(0, None, reason, detail=detail))
        if reason is not Reason.REJECTED:
            interventions.append(Intervention(0, None, Reason.REJECTED, detail=detail))
        # Hold the start: the robot stops where it is, and never at a target outside the URDF.
        hold = np.repeat(np.clip(start, self.robot.lower, self.robot.upper)[None], len(chunk), axis=0)  # (H, 14)
        return SafetyResult(hold, interventions, rejected=True)

    def _set_workspace(self, start: np.ndarray) -> None:
        """This check's box per end effector, (2, 3) each: the configured one, widened along an axis to where the
        frame starts when it starts outside, so that it may come back but never go further out."""
        ee = self.ee_positions(start)
        self._box_low = np.minimum(self.workspace_low, ee)
        self._box_high = np.maximum(self.workspace_high, ee)

    def _inside_box(self, ee: np.ndarray, frame: int | None = None) -> bool:
        """``ee``: (2, 3) both frames, or (3,) the one ``frame`` names; inside this check's box."""
        low, high = (self._box_low, self._box_high) if frame is None else (self._box_low[frame], self._box_high[frame])
        return bool(np.all(ee >= low - _TOL) and np.all(ee <= high + _TOL))

    def _unsafe_detail(self, t: int, q: np.ndarray) -> str:
        """What makes target ``t`` unsafe, named with its bound and amount."""
        colliding, ee = self.collisions.check(q)
        if colliding:
            return f"target {t}: collision " + ", ".join(self.collisions.colliding_pairs(q))
        parts = []
        for k, frame in enumerate(EE_FRAMES):
            for axis, name in enumerate("xyz"):
                value, low, high = ee[k, axis], self._box_low[k, axis], self._box_high[k, axis]
                if value > high + _TOL:
                    parts.append(f"{frame} {name} {value:.3f} m above its bound {high:.3f} m by {value - high:.3f} m")
                elif value < low - _TOL:
                    parts.append(f"{frame} {name} {value:.3f} m below its bound {low:.3f} m by {low - value:.3f} m")
        return f"target {t}: " + ("; ".join(parts) or "unsafe")

    def _target_safe(self, q: np.ndarray) -> bool:
        """Workspace and collisions of one target (one forward-kinematics pass)."""
        collides, ee = self.collisions.check(q)
        return not collides and self._inside_box(ee)

    def _budget_left(self, avoid: bool) -> bool:
        if avoid:
            return self.last_check_ik_solves["collision"] < self.config.max_collision_projections
        return self.last_check_ik_solves["plain"] < self.config.max_plain_projections

    def _solve_ik(self, seed: np.ndarray, poses: np.ndarray, dt: float | None, avoid: bool, iterations: int) -> np.ndarray | None:
        self.last_check_ik_solves["collision" if avoid else "plain"] += 1
        if avoid and self._ik_avoiding is None:
            self._ik_avoiding = BimanualIK(
                self.robot,
                margin=self.config.position_margin,
                avoid_collisions=True,
                collision_margin=self.config.collision_margin + 0.002,
                velocity_scale=self.config.velocity_scale,
            )
        if not avoid and self._ik is None:
            self._ik = BimanualIK(self.robot, margin=self.config.position_margin, velocity_scale=self.config.velocity_scale)
        ik = self._ik_avoiding if avoid else self._ik
        try:
            return ik.solve(seed, dict(zip(SIDES, poses)), dt=dt, iterations=iterations)
        except RuntimeError:  # placo's QP failures arrive as RuntimeError (placo.QPError is no exception class)
            return None  # infeasible from here: the caller rejects

    def _vector(self, value, name: str) -> np.ndarray:
        value = np.asarray(value, dtype=np.float64)
        if value.shape != (NUM_JOINTS,):
            raise SafetyError(f"{name} must be {NUM_JOINTS} joint values in JOINT_NAMES order, got shape {value.shape}")
        if not np.isfinite(value).all():
            bad = [JOINT_NAMES[j] for j in np.flatnonzero(~np.isfinite(value))]
            raise SafetyError(f"{name} must be finite, got NaN/inf at {bad}")
        return value

    def _log(self, result: SafetyResult) -> None:
        counts = result.counts()
        for reason, n in counts.items():
            self.totals[reason] = self.totals.get(reason, 0) + n
        if result.rejected:
            log.warning("chunk rejected, holding the current pose: %s", result.interventions[-1].detail)
        elif counts:
            log.info("chunk repaired: %s", counts)
        for item in result.interventions:
            log.debug("%s", item)
