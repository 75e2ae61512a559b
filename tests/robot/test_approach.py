"""The approach from wherever the arms stand to the policy's start pose: planned with the real safety layer.

From the DIYRobot's rest pose (every joint 0, both hands above the workspace box) the path to the URDF home pose
must be one the layer returns unchanged, at most half the URDF's speed and the layer's acceleration, every joint
starting and stopping together; a goal outside the limits or in collision is refused before anything moves."""

import json

import numpy as np
import pytest

from kinrt_edge.core.errors import ConfigError, SafetyError
from kinrt_edge.core.joints import JOINT_NAMES, NUM_JOINTS
from kinrt_edge.robot.approach import SPEED_FRACTION, check_goal, load_start_pose, plan_approach
from kinrt_edge.safety import SafetyLayer

REST = np.zeros(NUM_JOINTS)


@pytest.fixture(scope="module")
def safety():
    return SafetyLayer(20.0)


def test_from_rest_to_home_the_path_is_synchronized_bounded_and_ends_on_the_goal(safety):
    goal = safety.robot.home
    plan = plan_approach(REST, goal, safety, "start pose")
    path = np.vstack([REST, plan.targets])
    np.testing.assert_array_equal(plan.targets[-1], goal)
    # Synchronized: every moving joint has covered the same share of its distance at every step (a straight line).
    moving = np.abs(goal - REST) > 1e-6
    share = (path[:, moving] - REST[moving]) / (goal - REST)[moving]
    np.testing.assert_allclose(share, share[:, :1].repeat(moving.sum(), axis=1), atol=1e-9)
    assert np.all(np.diff(share[:, 0]) >= -1e-12)  # never backwards
    # Bounded: speed and acceleration within half of the layer's own limits (from rest and back to rest).
    step = np.diff(np.vstack([path, goal]), axis=0)
    assert np.all(np.abs(step) <= SPEED_FRACTION * safety.max_step + 1e-9)
    assert np.all(np.abs(np.diff(step, axis=0)) <= SPEED_FRACTION * safety.max_step_change + 1e-9)
    assert plan.peak_speed.max() > 0 and np.all(plan.peak_speed <= SPEED_FRACTION * safety.robot.velocity + 1e-9)
    assert plan.duration_s == pytest.approx(len(plan.targets) / 20.0)
    text = plan.describe(safety.robot.velocity)
    assert text.startswith(f"approach to the start pose: {len(plan.targets)} steps") and "left_joint3" in text


def test_every_step_of_the_plan_passes_the_real_layer_unchanged(safety):
    plan = plan_approach(REST, safety.robot.home, safety)
    hands = np.array([safety.ee_positions(q) for q in plan.targets])
    assert hands[0, :, 2].min() > safety.workspace_high[2]  # the path starts above the box...
    assert hands[-1, :, 2].max() <= safety.workspace_high[2] + 1e-6  # ...and ends inside it
    # The plain layer an episode uses, one short chunk at a time as the robot sends them: nothing changed.
    previous, step = REST, np.zeros(NUM_JOINTS)
    for first in range(0, len(plan.targets), 5):
        chunk = plan.targets[first : first + 5]
        result = safety.check(chunk, previous, step * 20.0)
        assert not result.rejected, [i.detail for i in result.interventions]
        np.testing.assert_allclose(result.targets, chunk, atol=1e-9)
        step, previous = chunk[-1] - np.vstack([previous, chunk])[-2], chunk[-1]


def test_a_plan_with_nothing_to_do_is_empty(safety):
    plan = plan_approach(safety.robot.home, safety.robot.home, safety)
    assert len(plan.targets) == 0 and plan.duration_s == 0.0


def test_a_goal_outside_the_limits_is_refused_naming_the_joint(safety):
    goal = safety.robot.home.copy()
    j = JOINT_NAMES.index("right_joint2")
    goal[j] = safety.upper[j] + 0.2
    with pytest.raises(ConfigError, match=r"right_joint2 at .* outside its limits .*--start-pose"):
        plan_approach(REST, goal, safety)


def colliding_pose(safety) -> np.ndarray:
    """A pose inside the limits with the two arms in each other's way, found the way a user could stumble on one."""
    rng = np.random.default_rng(0)
    for _ in range(5000):
        q = rng.uniform(safety.lower, safety.upper)
        if safety.collisions.check(q)[0]:
            return q
    raise AssertionError("no colliding pose found")


def test_a_goal_in_collision_is_refused_naming_the_pair(safety):
    with pytest.raises(ConfigError, match=r"in collision \(.+\)"):
        check_goal(colliding_pose(safety), safety, "start pose")


def test_a_path_through_a_collision_is_refused_before_anything_moves(safety):
    # Both ends free of collision, the straight line between them not: the layer must not let it through.
    rng = np.random.default_rng(1)
    bad = colliding_pose(safety)
    for _ in range(2000):
        a = np.clip(bad + rng.normal(0, 0.4, NUM_JOINTS), safety.lower, safety.upper)
        b = np.clip(2 * bad - a, safety.lower, safety.upper)
        if not safety.collisions.check(a)[0] and not safety.collisions.check(b)[0]:
            break
    else:
        raise AssertionError("no pair of free poses around a collision found")
    with pytest.raises(SafetyError, match=r"approach to the start pose is not safe at step \d+"):
        plan_approach(a, b, safety)


def test_the_start_pose_is_the_bundles_else_the_urdf_home(safety):
    rest, home = REST + 0.01, safety.robot.home
    pose, what = load_start_pose("bundle", home + 0.05, rest, home)
    np.testing.assert_allclose(pose, home + 0.05)
    assert what == "start pose (bundle)"
    pose, what = load_start_pose("bundle", None, rest, home)
    np.testing.assert_array_equal(pose, home)
    assert "URDF home" in what
    pose, what = load_start_pose("rest", None, rest, home)
    np.testing.assert_array_equal(pose, rest)


def test_a_start_pose_file_as_a_mapping_or_a_list(safety, tmp_path):
    home = safety.robot.home
    mapping = tmp_path / "pose.json"
    mapping.write_text(json.dumps({name: float(v) for name, v in zip(reversed(JOINT_NAMES), home[::-1])}))
    np.testing.assert_allclose(load_start_pose(str(mapping), None, REST, home)[0], home)
    listed = tmp_path / "list.json"
    listed.write_text(json.dumps(list(map(float, home))))
    np.testing.assert_allclose(load_start_pose(str(listed), None, REST, home)[0], home)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("{", "not readable JSON"),
        (json.dumps([0.0] * 13), "14 finite numbers"),
        (json.dumps([0.0] * 13 + [float("nan")]), "14 finite numbers"),
        (json.dumps([0.0] * 13 + [True]), "14 finite numbers"),
        (json.dumps({"left_joint1": 0.0}), r"missing \['left_joint2'"),
        (json.dumps({**{n: 0.0 for n in JOINT_NAMES}, "elbow": 1.0}), r"unknown \['elbow'\]"),
    ],
)
def test_a_bad_start_pose_file_is_one_error(tmp_path, content, message):
    path = tmp_path / "pose.json"
    path.write_text(content)
    with pytest.raises(ConfigError, match=message):
        load_start_pose(str(path), None, REST, REST)


def test_a_start_pose_that_is_neither_a_word_nor_a_file_is_refused(tmp_path):
    with pytest.raises(ConfigError, match=r"'bundle', 'rest' or a JSON file"):
        load_start_pose(str(tmp_path / "nope.json"), None, REST, REST)
