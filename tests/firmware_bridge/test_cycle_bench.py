"""The bridge cycle study (`python -m studies cycle_bench`) runs on the shipped DIYRobot table and prints its figures (no timing asserted)."""

import re
import subprocess
import sys


def test_cycle_bench_prints_a_cycle_time_for_both_at_arms():
    out = subprocess.run(
        [sys.executable, "-m", "studies", "cycle_bench", "--cycles", "5"], capture_output=True, text=True, timeout=120, check=True
    ).stdout
    assert "14 motors (left: robstride_at, right: robstride_at), 5 cycles:" in out
    p50, p95 = map(float, re.search(r"cycle p50 ([\d.]+) ms, p95 ([\d.]+) ms", out).groups())
    assert 0 < p50 <= p95
