"""The safety layer from the DIYRobot's rest pose, above the workspace box: a goal, not a wall.

From rest (every joint 0) both hands stand at z = 0.77 m, above the box's 0.60 m. Before, no target
near that start was safe, every chunk was rejected and the arms never moved. Now a hand that starts
outside the box may move toward it and never further out; a chunk the layer cannot make safe names
the bound, the joint and the amount.
"""

import numpy as np
import pytest

from kinrt_edge.core.joints import JOINT_NAMES
from kinrt_edge.safety import Reason, SafetyConfig, SafetyLayer

REST = np.zeros(len(JOINT_NAMES))


@pytest.fixture(scope="module")
def layer():
    return SafetyLayer(20.0)


def toward(layer, goal, steps=25):
    """A chunk from REST straight toward ``goal``, slow enough that no step is limited."""
    return REST + np.linspace(0, 1, steps + 1)[1:, None] * (goal - REST) * 0.3


def test_the_rest_pose_stands_above_the_box(layer):
    assert layer.ee_positions(REST)[:, 2].min() > layer.workspace_high[2] + 0.1
    assert not layer.is_safe_configuration(REST)  # outside the configured box: not a pose the policy may go to


def test_holding_the_rest_pose_is_safe(layer):
    result = layer.check(np.repeat(REST[None], 10, axis=0), REST)
    assert not result.rejected
    np.testing.assert_array_equal(result.targets, np.repeat(REST[None], 10, axis=0))


def test_from_rest_a_chunk_toward_the_box_is_accepted_unchanged(layer):
    chunk = toward(layer, layer.robot.home)
    result = layer.check(chunk, REST)
    assert not result.rejected, [i.detail for i in result.interventions]
    np.testing.assert_allclose(result.targets, chunk, atol=1e-9)
    z = np.array([layer.ee_positions(q)[:, 2] for q in result.targets])
    assert np.all(np.diff(z, axis=0) <= 1e-9)  # the hands come down toward the box


def test_from_rest_a_hand_never_goes_further_out_than_it_started(layer):
    # Lifting the elbows the other way raises the hands above where they started: not allowed.
    up = REST.copy()
    up[JOINT_NAMES.index("left_joint3")] = -0.45
    up[JOINT_NAMES.index("right_joint3")] = -0.45
    start_z = layer.ee_positions(REST)[:, 2]
    result = layer.check(toward(layer, up / 0.3, steps=10), REST)
    for q in result.targets:
        assert np.all(layer.ee_positions(q)[:, 2] <= start_z + 1e-6)
    assert (
        result.rejected
        or any(i.reason in (Reason.WORKSPACE_PROJECTED, Reason.REJECTED) for i in result.interventions)
        or (np.abs(result.targets - REST).max() < 1e-9)
    )


def test_a_refused_chunk_names_the_joint_the_bound_and_the_amount():
    layer = SafetyLayer(20.0, SafetyConfig(large_violation="reject"))
    home = layer.robot.home
    chunk = np.repeat(home[None], 5, axis=0)
    j = JOINT_NAMES.index("right_joint3")
    chunk[3, j] = 3.5  # 0.82 past the margined upper limit 2.68
    result = layer.check(chunk, home)
    assert result.rejected
    detail = result.interventions[-1].detail
    assert "target 3" in detail and "right_joint3" in detail and "3.5000" in detail and "past its limits" in detail
