"""The motion bounds the safety layer claims, checked against the URDF's own numbers (libfranka rate-limit style).

Position (URDF limits minus the margin), velocity (|dq|/dt <= v_max) and acceleration (|ddq|/dt^2 <= a_max)
at every step of what comes back, the boundary with the current motion (start, start_velocity) included, and
every state able to stop inside the limits at a_max. For each bound: a chunk just inside comes back unchanged,
one just outside is corrected and no longer violates anything. The checker here is written from the URDF
numbers (RobotModel) and a braking simulation, not from the layer's own arrays and formulas.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from kinrt_edge.core.errors import SafetyError
from kinrt_edge.core.joints import GRIPPER_INDICES, JOINT_NAMES, NUM_JOINTS
from kinrt_edge.safety import Reason, SafetyConfig, SafetyLayer

logging.getLogger("kinrt_edge.safety").setLevel(logging.ERROR)  # rejections are expected here: keep the log quiet

LAYER = SafetyLayer(control_hz=20.0)
ROBOT, DT, CFG = LAYER.robot, LAYER.dt, LAYER.config
HOME = ROBOT.home
ARM = ~np.isin(np.arange(NUM_JOINTS), GRIPPER_INDICES)
TOL = 1e-9  # per step, in joint units
SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


def limits(config: SafetyConfig = CFG):
    margin = np.where(ARM, config.position_margin, 0.0)
    v = config.velocity_scale * ROBOT.velocity * DT  # largest step
    a = config.acceleration_scale * ROBOT.acceleration * DT**2  # largest change of step
    return ROBOT.lower + margin, ROBOT.upper - margin, v, a


LOWER, UPPER, VSTEP, ASTEP = limits()
# Joints that can sit anywhere in their range with the rest of the robot at home (no collision, ee in the box):
# the starts near their limits exercise the motion bounds alone.
FREE = [
    j
    for j in range(NUM_JOINTS)
    if all(LAYER.is_safe_configuration(np.where(np.arange(NUM_JOINTS) == j, x, HOME)) for x in np.linspace(LOWER[j], UPPER[j], 40))
]


def stopping_room(step: float, a: float) -> float:
    """Distance still covered after a step of ``step`` when braking at ``a`` per step (simulated, not a formula)."""
    room, s = 0.0, abs(step)
    while s > 0:
        s = max(s - a, 0.0)
        room += s
    return room


def violations(targets, start, start_velocity=None, config: SafetyConfig = CFG) -> list[str]:
    """Every bound the returned targets break, named; the positions may lie outside the margined limits only
    no further out than the start (moving back in), never outside the URDF."""
    lower, upper, v, a = limits(config)
    start = np.asarray(start, float)
    velocity = np.zeros(NUM_JOINTS) if start_velocity is None else np.asarray(start_velocity, float)
    lo = np.maximum(ROBOT.lower, np.minimum(lower, start))
    hi = np.minimum(ROBOT.upper, np.maximum(upper, start))
    path = np.vstack([start, targets])
    steps = np.diff(np.vstack([start - velocity * DT, path]), axis=0)  # steps[0]: the current motion
    found = []
    for t, j in zip(*np.nonzero((targets < lo - TOL) | (targets > hi + TOL))):
        found.append(f"position: step {t} {JOINT_NAMES[j]} at {targets[t, j]:.4f} outside [{lo[j]:.4f}, {hi[j]:.4f}]")
    for t, j in zip(*np.nonzero(np.abs(steps[1:]) > v + TOL)):
        found.append(f"velocity: step {t} {JOINT_NAMES[j]} {steps[t + 1, j] / DT:.3f} over {v[j] / DT:.3f}")
    for t, j in zip(*np.nonzero(np.abs(np.diff(steps, axis=0)) > a + TOL)):
        found.append(f"acceleration: step {t} {JOINT_NAMES[j]} {(steps[t + 1, j] - steps[t, j]) / DT**2:.2f} over {a[j] / DT**2:.2f}")
    last, step = path[-1], steps[-1]
    for j in range(NUM_JOINTS):  # the last state must be able to stop inside the limits: the next chunk can follow
        room = hi[j] - last[j] if step[j] > 0 else last[j] - lo[j]
        if stopping_room(step[j], a[j]) > room + 1e-7:
            found.append(f"braking: {JOINT_NAMES[j]} cannot stop inside its limits at a_max")
    return found


def reasons(result):
    return {i.reason for i in result.interventions}


def hold(q, n=20):
    return np.repeat(np.asarray(q, float)[None], n, axis=0)


def assert_bounded_or_rejected(result, start, start_velocity=None, config=CFG):
    """The contract: every bound holds on what comes back, or the chunk is rejected and holds inside the URDF."""
    assert np.all(result.targets >= ROBOT.lower - TOL) and np.all(result.targets <= ROBOT.upper + TOL), "target outside the URDF"
    if result.rejected:
        assert result.interventions[-1].reason is Reason.REJECTED and result.interventions[-1].detail
        np.testing.assert_array_equal(result.targets, hold(np.clip(start, ROBOT.lower, ROBOT.upper), len(result.targets)))
    else:
        assert violations(result.targets, start, start_velocity, config) == []


# ---------------------------------------------------------------------- the defects, one by one


@pytest.mark.parametrize("joint", ["left_joint6", "right_joint4", "left_gripper"])
@pytest.mark.parametrize("chunk_kind", ["hold", "continue", "back"])
def test_full_speed_next_to_a_limit_is_rejected_not_overrun(joint, chunk_kind):
    """At v_max 0.05 rad (2 mm for a gripper) from a limit the joint cannot stop in time at a_max: the layer used to
    return a chunk breaking the acceleration bound up to 10x (labelled acceleration_limited); it must hold instead."""
    j = JOINT_NAMES.index(joint)
    start = HOME.copy()
    start[j] = UPPER[j] - (0.002 if j in GRIPPER_INDICES else 0.05)
    velocity = np.zeros(NUM_JOINTS)
    velocity[j] = VSTEP[j] / DT
    chunk = hold(start)
    if chunk_kind == "continue":  # the policy keeps going, past the limit
        chunk[:, j] = start[j] + VSTEP[j] * np.arange(1, len(chunk) + 1)
    elif chunk_kind == "back":  # the policy turns round: the joint still cannot stop before the limit
        chunk[:, j] = start[j] - 30 * VSTEP[j]
    result = LAYER.check(chunk, start, velocity)
    assert result.rejected and Reason.CANNOT_STOP in reasons(result)
    assert_bounded_or_rejected(result, start, velocity)


def test_full_speed_with_room_to_stop_brakes_within_every_bound():
    """The same motion with room to brake is not rejected: it stops inside the limit at a_max at most."""
    j = JOINT_NAMES.index("left_joint6")
    start = HOME.copy()
    start[j] = UPPER[j] - 0.5
    velocity = np.zeros(NUM_JOINTS)
    velocity[j] = VSTEP[j] / DT
    chunk = hold(start)
    chunk[:, j] = np.minimum(start[j] + VSTEP[j] * np.arange(1, len(chunk) + 1), UPPER[j] + 0.05)  # on past the limit
    result = LAYER.check(chunk, start, velocity)
    assert not result.rejected and violations(result.targets, start, velocity) == []
    assert result.targets[-1, j] == result.targets[-2, j] == pytest.approx(UPPER[j])  # at rest on the limit at the end


@pytest.mark.parametrize("speed", [100.0, -100.0, 5.0])
def test_start_velocity_beyond_the_urdf_is_clipped_and_recorded(speed):
    """100 rad/s used to be taken as it came: the chunk broke the acceleration bound 167x with no intervention."""
    j = JOINT_NAMES.index("left_joint6")
    velocity = np.zeros(NUM_JOINTS)
    velocity[j] = speed
    result = LAYER.check(hold(HOME), HOME, velocity)
    clipped = [i for i in result.interventions if i.reason is Reason.START_VELOCITY_CLIPPED]
    assert [i.joint for i in clipped] == ["left_joint6"]
    assert clipped[0].before == speed and clipped[0].after == pytest.approx(np.sign(speed) * ROBOT.velocity[j])
    assert not result.rejected  # from home the wrist has room to brake from v_max
    assert violations(result.targets, HOME, np.clip(velocity, -ROBOT.velocity, ROBOT.velocity)) == []


def test_start_velocity_within_the_urdf_is_not_an_intervention():
    velocity = 0.5 * ROBOT.velocity * np.where(np.arange(NUM_JOINTS) % 2 == 0, 1.0, -1.0)
    result = LAYER.check(hold(HOME), HOME, velocity)
    assert Reason.START_VELOCITY_CLIPPED not in reasons(result)


@pytest.mark.parametrize("joint", ["left_joint6", "right_joint5", "right_gripper"])
@pytest.mark.parametrize("outside", [0.3, 1.0])
def test_start_far_outside_the_urdf_is_rejected_with_targets_inside_it(joint, outside):
    """A start 0.3 rad outside the URDF used to come back as the "safe" hold 0.3 rad outside it."""
    j = JOINT_NAMES.index(joint)
    start = HOME.copy()
    start[j] = ROBOT.upper[j] + outside * (0.1 if j in GRIPPER_INDICES else 1.0)
    result = LAYER.check(hold(HOME), start)
    assert result.rejected and Reason.START_OUTSIDE_LIMITS in reasons(result)
    assert_bounded_or_rejected(result, start)
    assert np.all(result.targets[:, j] == ROBOT.upper[j])  # the nearest pose inside the URDF


def test_start_in_the_margin_band_moves_back_inside_at_bounded_rates():
    """A start between the margined limit and the URDF limit (a joint parked at its stop): the chunk moves back
    inside at bounded velocity and acceleration, never further out than the start. With a 0.1 rad margin the
    first target used to jump the whole band in one step (3x the acceleration bound), unreported."""
    config = SafetyConfig(position_margin=0.1)
    layer = SafetyLayer(20.0, config)
    lower, upper, _, _ = limits(config)
    j = JOINT_NAMES.index("left_joint6")
    start = HOME.copy()
    start[j] = ROBOT.upper[j] - 0.01  # 0.09 outside the margined limit
    result = layer.check(hold(start, 30), start)  # the policy asks to stay there: clamped inside
    assert violations(result.targets, start, None, config) == []
    assert not result.rejected and Reason.START_OUTSIDE_LIMITS in reasons(result)
    assert np.all(result.targets[:, j] <= start[j]) and np.all(np.diff(result.targets[:, j]) <= TOL)  # only inward
    assert result.targets[-1, j] == pytest.approx(upper[j])  # and inside by the end


def test_start_a_hair_outside_the_urdf_recovers():
    """A measured pose a hair past a joint stop (sensor noise) is not a reason to freeze: one bounded step back."""
    j = JOINT_NAMES.index("left_gripper")
    start = HOME.copy()
    start[j] = ROBOT.lower[j] - 1e-5
    result = LAYER.check(hold(HOME), start)
    assert not result.rejected
    assert violations(result.targets, start) == []
    assert np.all(result.targets >= ROBOT.lower) and np.all(result.targets <= ROBOT.upper)


@pytest.mark.parametrize(
    "start, velocity, match",
    [
        (np.zeros(7), None, "start"),
        (np.full(NUM_JOINTS, np.inf), None, "start"),
        (HOME, np.zeros(13), "start_velocity"),
        (HOME, np.full(NUM_JOINTS, np.nan), "start_velocity"),
        (HOME, np.zeros((2, NUM_JOINTS)), "start_velocity"),
    ],
)
def test_bad_starts_get_clear_errors(start, velocity, match):
    with pytest.raises(SafetyError, match=match):
        LAYER.check(hold(HOME), start, velocity)


def test_collision_repairs_per_check_are_capped():
    """Arms driven into each other: every target of the tail needs a collision-avoiding IK projection (about 2 ms
    each): the check used to run one per unsafe target (20 here, 35 ms; 50 and 110+ ms, over two control periods,
    for a chunk starting folded into a collision). They are capped; the rest is bounded braking, or a rejection."""
    crossing = HOME.copy()
    crossing[[0, 7]] = (-1.2, 1.2)
    crossing[[1, 8]] = 1.0
    chunk = HOME + np.linspace(0, 1, 50)[:, None] * (crossing - HOME)
    result = LAYER.check(chunk, HOME)
    assert 0 < LAYER.last_check_ik_solves["collision"] <= CFG.max_collision_projections
    assert_bounded_or_rejected(result, HOME)
    assert result.rejected or all(LAYER.is_safe_configuration(q) for q in result.targets)


def test_no_collision_repair_at_all_is_still_safe():
    """With the budget at zero the layer brakes short of the collision or rejects, never lets one through."""
    layer = SafetyLayer(20.0, SafetyConfig(max_collision_projections=0))
    crossing = HOME.copy()
    crossing[[0, 7]] = (-1.2, 1.2)
    crossing[[1, 8]] = 1.0
    chunk = HOME + np.linspace(0, 1, 50)[:, None] * (crossing - HOME)
    result = layer.check(chunk, HOME)
    assert layer.last_check_ik_solves["collision"] == 0
    assert_bounded_or_rejected(result, HOME)
    assert all(layer.is_safe_configuration(q) for q in result.targets)


def test_every_bound_is_verified_on_what_is_returned():
    """The final verification is the last word: a target that breaks a bound is a rejection with the bound named."""
    start = HOME.copy()
    bad = hold(start, 5)
    bad[2:, 5] += 0.5  # a jump of 0.5 rad in one step
    problem = LAYER.verify(bad, start, np.zeros(NUM_JOINTS))
    assert "velocity" in problem and "left_joint6" in problem and "step 2" in problem
    bad = hold(start, 5)
    bad[2:, 5] += 1.5 * VSTEP[5] * 0.5  # within v_max but from rest in one step: 3.75x the acceleration bound
    assert "acceleration" in LAYER.verify(bad, start, np.zeros(NUM_JOINTS))
    bad = hold(start, 5)
    bad[:, 6] = UPPER[6] + 0.001
    assert "limit" in LAYER.verify(bad, start, np.zeros(NUM_JOINTS))
    assert LAYER.verify(hold(start, 5), start, np.zeros(NUM_JOINTS)) == ""


# ---------------------------------------------------------------------- properties, near the limits


@st.composite
def near_limit(draw, spread: float = 0.3):
    """(joint, side, start): the rest of the robot at home, one free joint within ``spread`` rad of a margined
    limit (mm for a gripper, 2 mm per 0.1); side +1 = the upper limit."""
    j = draw(st.sampled_from(FREE))
    side = draw(st.sampled_from([1.0, -1.0]))
    scale = 0.02 if j in GRIPPER_INDICES else 1.0
    distance = draw(st.floats(0.0, spread)) * scale
    start = HOME.copy()
    start[j] = (UPPER[j] - distance) if side > 0 else (LOWER[j] + distance)
    return j, side, start


def smooth_ramp(start: float, end: float, n: int) -> np.ndarray:
    """A cosine ramp from rest to rest in n steps (gentle: far inside the velocity and acceleration bounds)."""
    s = 0.5 - 0.5 * np.cos(np.pi * np.arange(1, n + 1) / n)
    return start + s * (end - start)


@SETTINGS
@given(where=near_limit(), gap=st.floats(1e-6, 1e-3), n=st.integers(10, 40))
def test_position_just_inside_the_limit_passes_untouched(where, gap, n):
    j, side, start = where
    limit = UPPER[j] if side > 0 else LOWER[j]
    chunk = hold(start, n)
    chunk[:, j] = smooth_ramp(start[j], limit - side * gap, n)
    assert violations(chunk, start) == []  # the generator's own chunk is inside every bound
    result = LAYER.check(chunk, start)
    assert result.interventions == [] and not result.rejected
    np.testing.assert_array_equal(result.targets, chunk)


@SETTINGS
@given(where=near_limit(), over=st.floats(1e-4, 0.05), n=st.integers(10, 40))
def test_position_just_outside_the_limit_is_clamped_within_every_bound(where, over, n):
    j, side, start = where
    limit = UPPER[j] if side > 0 else LOWER[j]
    over *= 0.1 if j in GRIPPER_INDICES else 1.0
    chunk = hold(start, n)
    chunk[:, j] = smooth_ramp(start[j], limit + side * over, n)
    result = LAYER.check(chunk, start)
    assert not result.rejected and Reason.POSITION_CLAMPED in reasons(result)
    assert violations(result.targets, start) == []
    assert result.targets[-1, j] == pytest.approx(limit)  # as close as the limit allows


def _moving_away(j: int, side: float, start: np.ndarray, step: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The joint moving away from its near limit at ``step`` per step, from the start and on through the chunk."""
    velocity = np.zeros(NUM_JOINTS)
    velocity[j] = -side * step / DT
    chunk = hold(start, n)
    chunk[:, j] = start[j] - side * step * np.arange(1, n + 1)
    return chunk, velocity


@SETTINGS
@given(where=near_limit(), slack=st.floats(1e-6, 0.05), n=st.integers(1, 6))
def test_velocity_just_inside_the_limit_passes_untouched(where, slack, n):
    j, side, start = where
    chunk, velocity = _moving_away(j, side, start, (1 - slack) * VSTEP[j], n)
    assume(violations(chunk, start, velocity) == [])  # short enough to stop before the far limit
    result = LAYER.check(chunk, start, velocity)
    assert result.interventions == [] and not result.rejected
    np.testing.assert_array_equal(result.targets, chunk)


@SETTINGS
@given(where=near_limit(), excess=st.floats(1e-4, 0.1), n=st.integers(1, 6))
def test_velocity_just_outside_the_limit_is_limited_within_every_bound(where, excess, n):
    j, side, start = where
    chunk, _ = _moving_away(j, side, start, (1 + excess) * VSTEP[j], n)
    at_vmax, velocity = _moving_away(j, side, start, VSTEP[j], n)  # already at v_max: the chunk asks for more
    assume(violations(at_vmax, start, velocity) == [])  # room to go on at v_max and stop before the far limit
    result = LAYER.check(chunk, start, velocity)
    assert Reason.VELOCITY_LIMITED in reasons(result)
    assert_bounded_or_rejected(result, start, velocity)
    assert not result.rejected


def _accelerating_away(j: int, side: float, start: np.ndarray, change: float, moving: bool) -> tuple[np.ndarray, np.ndarray]:
    """Away from the near limit: speed up by ``change`` per step for 3 steps, then slow down by as much to the
    speed it had (0 or v_max / 4), then hold that speed for 2 steps."""
    base = 0.25 * VSTEP[j] if moving else 0.0
    steps = base + change * np.array([1, 2, 3, 3, 2, 1, 0, 0])
    velocity = np.zeros(NUM_JOINTS)
    velocity[j] = -side * base / DT
    chunk = hold(start, len(steps))
    chunk[:, j] = start[j] - side * np.cumsum(steps)
    return chunk, velocity


@SETTINGS
@given(where=near_limit(), slack=st.floats(1e-6, 0.05), moving=st.booleans())
def test_acceleration_just_inside_the_limit_passes_untouched(where, slack, moving):
    j, side, start = where
    chunk, velocity = _accelerating_away(j, side, start, (1 - slack) * ASTEP[j], moving)
    assume(violations(chunk, start, velocity) == [])  # a gripper may lack the room
    result = LAYER.check(chunk, start, velocity)
    assert result.interventions == [] and not result.rejected
    np.testing.assert_array_equal(result.targets, chunk)


@SETTINGS
@given(where=near_limit(), excess=st.floats(1e-3, 0.1), moving=st.booleans())
def test_acceleration_just_outside_the_limit_is_limited_within_every_bound(where, excess, moving):
    j, side, start = where
    chunk, velocity = _accelerating_away(j, side, start, (1 + excess) * ASTEP[j], moving)
    result = LAYER.check(chunk, start, velocity)
    assert not result.rejected and Reason.ACCELERATION_LIMITED in reasons(result)
    assert violations(result.targets, start, velocity) == []


@SETTINGS
@given(
    where=near_limit(spread=0.6),
    speed=st.floats(-1.5, 1.5),
    seed=st.integers(0, 2**32 - 1),
    kind=st.sampled_from(["hold", "noise", "far", "jump"]),
)
def test_whatever_the_chunk_and_the_current_motion_every_bound_holds_or_it_is_rejected(where, speed, seed, kind):
    """Any chunk, any start velocity (up to 1.5x the URDF's) from near a limit: the contract holds."""
    j, side, start = where
    rng = np.random.default_rng(seed)
    velocity = np.zeros(NUM_JOINTS)
    velocity[j] = speed * ROBOT.velocity[j]
    chunk = hold(start, 16)
    if kind == "noise":
        chunk = chunk + rng.normal(0, 0.05, chunk.shape) * np.where(ARM, 1.0, 0.01)
    elif kind == "far":
        chunk[:, j] = rng.uniform(-4, 4)
    elif kind == "jump":
        chunk[rng.integers(0, 16) :, j] += rng.normal(0, 1.0)
    result = LAYER.check(chunk, start, velocity)
    assert_bounded_or_rejected(result, start, np.clip(velocity, -ROBOT.velocity, ROBOT.velocity))


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), speed=st.floats(0.0, 1.0))
def test_from_any_start_in_the_urdf_even_a_colliding_one_nothing_unsafe_comes_back(seed, speed):
    """Starts anywhere in the URDF range (often in collision, as a random measured state may be), moving:
    a result that is not a rejection keeps every bound and has no unsafe target."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(ROBOT.lower, ROBOT.upper)
    velocity = speed * ROBOT.velocity * rng.choice([-1.0, 1.0], NUM_JOINTS)
    chunk = start + np.cumsum(rng.normal(0, 0.05, (20, NUM_JOINTS)), axis=0) * np.where(ARM, 1.0, 0.01)
    result = LAYER.check(chunk, start, velocity)
    assert_bounded_or_rejected(result, start, velocity)
    if not result.rejected:
        # the box is a goal, not a wall: a hand that starts outside it may stay there, never go further out
        start_ee = LAYER.ee_positions(start)
        low, high = np.minimum(LAYER.workspace_low, start_ee), np.maximum(LAYER.workspace_high, start_ee)
        for q in result.targets:
            collides, ee = LAYER.collisions.check(q)
            assert not collides and np.all(ee >= low - TOL) and np.all(ee <= high + TOL)
