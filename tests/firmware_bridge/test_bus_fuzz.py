"""Fuzzed policy outputs (NaN, inf, huge, wildly oscillating) never put an out-of-limit frame on the bus.

One bridge runs every hypothesis example in turn; a third bus logs every frame
on the channel, and each MIT frame is decoded and checked against the motor
table: position inside the soft limits, step from the previous frame to the
same motor within max_velocity * period, velocity, gains and torque in bounds;
for Damiao and for RobStride (the ``family`` fixture).
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

N = 14
wild = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-4.0, 4.0),
)
vectors = st.lists(wild, min_size=N, max_size=N)
oscillating = st.builds(
    lambda amplitude, n, offset: [[offset + amplitude * (-1) ** k] * N for k in range(n)],
    st.floats(0.01, 1e6),
    st.integers(2, 12),
    st.floats(-1.0, 1.0),
)
sequences = st.one_of(st.lists(vectors, min_size=1, max_size=8), oscillating)


def test_no_out_of_limit_frame_ever_leaves_the_bridge(rig):
    limited = []
    with rig() as r:
        r.bus.open()
        r.bus.enable()

        @settings(max_examples=40, deadline=None, database=None)
        @given(sequence=sequences)
        def drive(sequence):
            for targets in sequence:
                limited.extend(r.bus.command(np.array(targets, dtype=float)).limited)

        drive()
        r.bus.close()  # parking frames are checked too
        assert r.bus.trip is None and r.bus.report.parked
        frames = r.log.mit_frames()

    step = r.family.quantum
    period = r.bus.period_s
    last: dict[str, float] = {}
    checked = 0
    for joint, f in frames:
        m = r.table.motor(joint)
        q_eps = step(m, "q") / m.scale
        v_eps = step(m, "v") / m.scale
        q = m.to_joint(f.position)
        assert m.lower - q_eps <= q <= m.upper + q_eps, f"{m.joint} position {q} outside [{m.lower}, {m.upper}]"
        assert abs(m.velocity_to_joint(f.velocity)) <= m.max_velocity + v_eps, f"{m.joint} velocity {f.velocity}"
        assert f.kp <= m.kp + step(m, "kp") and f.kd <= max(m.kd, r.table.bridge.damping_kd) + step(m, "kd")
        assert abs(f.torque) <= step(m, "t")
        if m.joint in last:
            jump = abs(q - last[m.joint])
            assert jump <= m.max_velocity * period + 2 * q_eps, f"{m.joint} setpoint jumped {jump} in one frame"
        last[m.joint] = q
        checked += 1
    assert checked > 14 * 40  # every example reached the bus
    reasons = {why for _, why in limited}
    assert any("not finite" in w for w in reasons) and any("clamped" in w for w in reasons)
    assert any("rate-limited" in w for w in reasons)
