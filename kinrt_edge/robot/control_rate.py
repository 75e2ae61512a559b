"""The rate the robot is commanded at: the robot's own fact, which a bundle or a policy server must agree with.

    control_hz = resolve_control_hz(table, options.control_hz, manifest.control_hz, "the policy server ws://...", remote=True)

The motor table's ``[bus] control_hz`` is the rate (``--control-hz`` may repeat it, never change it); a table
without one takes ``--control-hz``, or a local bundle's rate, but never a policy server's alone: a server would
then set how far the motors move each tick (``control_hz: 2`` ran 20 Hz bounds at 2 Hz). The policy's rate must
equal the robot's; anything else is one ConfigError, before anything opens, naming both values and their sources.
"""

from __future__ import annotations

import math

from firmware_bridge.motor_table import CONTROL_HZ_RANGE, MotorTable
from kinrt_edge.core.errors import ConfigError


def _same(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=0.0, abs_tol=1e-6)  # the executor's own tolerance (check_policy_fits)


def resolve_control_hz(table: MotorTable, options_hz: float | None, manifest_hz: float, source: str, *, remote: bool) -> float:
    """The robot's rate, checked against the policy's ``manifest_hz`` (from ``source``: a bundle, or a server when
    ``remote``); ``options_hz``: ``--control-hz`` (None: not given)."""
    table_hz = table.control_hz
    if table_hz is not None:
        if options_hz is not None and not _same(float(options_hz), table_hz):
            raise ConfigError(
                f"--control-hz {options_hz:g} differs from the robot's rate, {table_hz:g} Hz ([bus] control_hz in {table.source}); "
                "drop --control-hz, or change the table if the robot really runs at another rate"
            )
        robot_hz, robot_source = float(table_hz), f"[bus] control_hz in {table.source}"
    elif options_hz is not None:
        lo, hi = CONTROL_HZ_RANGE
        if not lo <= options_hz <= hi:
            raise ConfigError(f"--control-hz {options_hz:g} is outside {lo:g}..{hi:g} Hz")
        robot_hz, robot_source = float(options_hz), "--control-hz"
    elif remote:
        raise ConfigError(
            f"{table.source} sets no [bus] control_hz, and the rate of {source} ({manifest_hz:g} Hz) is not the robot's to "
            "decide; set [bus] control_hz in the table or give --control-hz"
        )
    else:
        return float(manifest_hz)  # a local bundle, trained for this robot, on a table that does not say
    if not _same(float(manifest_hz), robot_hz):
        raise ConfigError(
            f"{source} runs at {manifest_hz:g} Hz but the robot at {robot_hz:g} Hz ({robot_source}); "
            f"use a policy trained for {robot_hz:g} Hz control"
        )
    return robot_hz
