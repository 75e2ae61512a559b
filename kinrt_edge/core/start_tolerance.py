"""How near its start pose a joint must stand before the policy runs: `run --robot`'s approach settles the arms within
these (kinrt_edge/robot/approach.py), and `collect --from-approach` starts sim episodes within them, where the
approach leaves the real robot."""

from __future__ import annotations

import numpy as np

from kinrt_edge.core.joints import GRIPPER_INDICES, NUM_JOINTS

ARM_TOLERANCE = 0.02  # rad: an arm joint is at its goal
GRIPPER_TOLERANCE = 0.002  # m of finger travel


def start_tolerance() -> np.ndarray:
    """(14,) each joint's tolerance, JOINT_NAMES order."""
    return np.where(np.isin(np.arange(NUM_JOINTS), GRIPPER_INDICES), GRIPPER_TOLERANCE, ARM_TOLERANCE)
