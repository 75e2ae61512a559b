"""A move in joint space where every joint starts and stops together: the profile of the robot's approach to its start
pose (kinrt_edge/robot/approach.py)."""

from __future__ import annotations

import math

import numpy as np

from kinrt_edge.core.joints import NUM_JOINTS


def synchronized_trapezoid(start, goal, v_max, a_max, dt) -> np.ndarray:
    """Targets at dt along q(t) = start + s(t) (goal - start), s a trapezoid (or triangle) in time from 0 to 1 whose
    speed and acceleration keep every joint within ``v_max``/``a_max``; the last target is ``goal`` exactly."""
    distance = np.abs(goal - start)
    moving = distance > 1e-9
    if not moving.any():
        return np.empty((0, NUM_JOINTS))
    speed = float(np.min(v_max[moving] / distance[moving]))  # of s, per second
    accel = float(np.min(a_max[moving] / distance[moving]))
    if speed * speed / accel >= 1.0:  # never reaches full speed: accelerate half the way, brake the other half
        ramp = duration = 2.0 * math.sqrt(1.0 / accel)
        ramp /= 2.0
        speed = accel * ramp
    else:
        ramp = speed / accel
        duration = 1.0 / speed + ramp
    steps = max(1, math.ceil(duration / dt - 1e-9))
    t = np.minimum(np.arange(1, steps + 1) * dt, duration)
    s = np.where(
        t < ramp,
        0.5 * accel * t**2,
        np.where(t <= duration - ramp, 0.5 * accel * ramp**2 + speed * (t - ramp), 1.0 - 0.5 * accel * (duration - t) ** 2),
    )
    s[-1] = 1.0
    return start + np.clip(s, 0.0, 1.0)[:, None] * (goal - start)
