"""Scripted experts: a task's waypoints turned into joint targets at the control rate with PlaCo IK.

The API another tool (``kinrt-edge collect``) records demonstrations with::

    sim = DIYRobotSim("handover_pen", image_size=96)
    sim.reset(seed)
    for targets in ScriptedExpert(sim, seed):      # (14,) absolute joint targets, JOINT_NAMES order
        observation = sim.read_state(), sim.read_images()
        sim.send_targets(targets)                 # apply each target before asking for the next
    sim.succeeded                                  # the task's physics-based success test, latched

or, in one call, :func:`scripted_episode` (resets the sim, then yields).

How a target is made: between two waypoints each end-effector pose follows
a minimum-jerk profile (straight line in position, geodesic in rotation);
at every control step PlaCo moves the arm toward the interpolated pose with
joint limits (shrunk by the safety margin) and velocity limits on, starting
from the previous target, so the result is smooth and within limits. Grippers
follow the same profile in joint space. Randomness, all from the seed: each
waypoint's duration is scaled by up to +-``timing_jitter`` and its position is
perturbed by a few millimetres (``position_noise``), on top of the task's own
randomized object poses.

The script starts from the pose the sim was reset to, as measured: home, or a little off it for an episode that
starts where `run --robot`'s approach leaves the arms (``kinrt-edge collect --from-approach``).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pinocchio as pin

from kinrt_edge.core.joints import GRIPPER_INDICES
from kinrt_edge.safety.ik import BimanualIK
from kinrt_edge.safety.robot_model import SIDES
from kinrt_edge.sim.env import DIYRobotSim

IK_MARGIN = 0.03  # rad inside the URDF limits; the safety layer's margin is smaller, so demos pass it untouched
SPEED_FRACTION = 0.8  # of the URDF velocity limits, for the arms (IK) and the grippers (clipped)


def min_jerk(s: float) -> float:
    """Minimum-jerk progress for s in [0, 1]: zero velocity and acceleration at both ends."""
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def interpolate_pose(start: np.ndarray, goal: np.ndarray, s: float) -> np.ndarray:
    """Pose a fraction ``s`` of the way from start to goal (lerp position, geodesic rotation)."""
    pose = np.eye(4)
    pose[:3, 3] = (1.0 - s) * start[:3, 3] + s * goal[:3, 3]
    pose[:3, :3] = start[:3, :3] @ pin.exp3(s * pin.log3(start[:3, :3].T @ goal[:3, :3]))
    return pose


class ScriptedExpert:
    """Iterates joint targets (14,) for one episode of ``sim``'s task; ``sim`` must be reset first."""

    def __init__(self, sim: DIYRobotSim, seed: int, *, timing_jitter: float = 0.15, position_noise: float = 0.002):
        self.sim = sim
        self.rng = np.random.default_rng([int(seed), 7])  # its own stream, apart from the scene's
        self.timing_jitter = timing_jitter
        self.position_noise = position_noise
        self.ik = BimanualIK(sim.robot, margin=IK_MARGIN, velocity_scale=SPEED_FRACTION)
        self.gripper_speed = SPEED_FRACTION * sim.robot.velocity[list(GRIPPER_INDICES)]
        self.gripper_accel = SPEED_FRACTION * sim.robot.acceleration[list(GRIPPER_INDICES)]

    def _gripper_duration(self, distance: float, n: int) -> float:
        """Shortest minimum-jerk move of a gripper over ``distance`` within its speed and acceleration limits."""
        # A min-jerk move of length d over T peaks at 1.875 d/T in speed and 5.774 d/T^2 in acceleration.
        return max(1.875 * distance / self.gripper_speed[n], np.sqrt(5.774 * distance / self.gripper_accel[n]))

    def __iter__(self) -> Iterator[np.ndarray]:
        sim = self.sim
        q = sim.read_state()
        poses = {side: sim.ee_pose(side) for side in SIDES}
        grippers = {side: float(q[i]) for side, i in zip(SIDES, GRIPPER_INDICES)}
        for waypoint in sim.task.plan(sim, self.rng):
            duration = waypoint.duration * self.rng.uniform(1 - self.timing_jitter, 1 + self.timing_jitter)
            for n, side in enumerate(SIDES):
                if waypoint.gripper(side) is not None:
                    distance = abs(waypoint.gripper(side) - grippers[side])
                    duration = max(duration, self._gripper_duration(distance, n))
            steps = max(1, round(duration * sim.control_hz))
            goals = {}
            for side in SIDES:
                goal = waypoint.pose(side)
                if goal is not None:
                    goal = goal.copy()
                    goal[:3, 3] += self.rng.normal(0.0, self.position_noise, 3)
                goals[side] = goal
            start_poses, start_grippers = dict(poses), dict(grippers)
            for k in range(1, steps + 1):
                s = min_jerk(k / steps)
                targets = {side: interpolate_pose(start_poses[side], goals[side], s) if goals[side] is not None else None for side in SIDES}
                q = self.ik.solve(q, targets, dt=sim.control_dt, iterations=2)
                for side, i in zip(SIDES, GRIPPER_INDICES):
                    goal = waypoint.gripper(side)
                    if goal is not None:
                        q[i] = start_grippers[side] + s * (goal - start_grippers[side])
                yield q.copy()
            for side in SIDES:
                if goals[side] is not None:
                    poses[side] = goals[side]
                if waypoint.gripper(side) is not None:
                    grippers[side] = float(waypoint.gripper(side))


def scripted_episode(sim: DIYRobotSim, seed: int, start_pose: np.ndarray | None = None, **expert_options) -> Iterator[np.ndarray]:
    """Reset ``sim`` with ``seed`` (the arms at ``start_pose``, default home) and yield the expert's joint targets;
    the caller sends each one."""
    sim.reset(seed, start_pose)
    return iter(ScriptedExpert(sim, seed, **expert_options))
