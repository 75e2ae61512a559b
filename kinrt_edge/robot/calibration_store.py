"""Where calibrations live, and which one a robot run uses.

``--robot diyrobot`` names the real DIYRobot: the shipped ``firmware_bridge/diyrobot.toml`` (unless
``--motors``), its channels (unless ``--channel``) and its calibration. A table's calibration is
``--calibration FILE``, else ``$KINRT_EDGE_CALIBRATION_DIR/<table stem>.toml``, else
``~/.config/kinrt-edge/calibration/<table stem>.toml``.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from firmware_bridge.calibration import Calibration, check_matches
from firmware_bridge.motor_table import MotorTable
from kinrt_edge.core.errors import ConfigError

DIYROBOT = "diyrobot"
CALIBRATION_DIR_ENV = "KINRT_EDGE_CALIBRATION_DIR"


def robot_table_path(robot: str, motors: Path | None) -> Path | None:
    """The motor table a robot runs with: ``--motors``, the shipped diyrobot.toml for ``diyrobot``, else None (the default)."""
    if motors is not None:
        return motors
    if robot == DIYROBOT:
        return Path(str(resources.files("firmware_bridge").joinpath("diyrobot.toml")))
    return None


def default_calibration_path(table: MotorTable) -> Path:
    folder = os.environ.get(CALIBRATION_DIR_ENV) or Path.home() / ".config" / "kinrt-edge" / "calibration"
    return Path(folder) / f"{Path(table.source).stem}.toml"


def how_to_calibrate(table: MotorTable, robot: str, path: Path) -> str:
    motors = "" if robot == DIYROBOT else f" --motors {table.source}"
    return f"make one with kinrt-edge calibrate --robot {robot}{motors} -o {path}, then run with --calibration {path}"


def resolve_calibration(table: MotorTable, robot: str, path: Path | None, *, dry_run: bool) -> Calibration | None:
    """The calibration to apply (checked against the table), or None; refuses, before anything opens, an enabling run
    of a table that needs one when there is none. A dry run enables nothing, so it may go without."""
    if path is None and not table.calibration_required:
        return None
    chosen = path or default_calibration_path(table)
    if path is None and not chosen.exists():
        if dry_run:
            return None
        raise ConfigError(
            f"{table.source} needs a calibration before its motors may be enabled (its zero offsets are placeholders) and "
            f"there is none at {chosen}: {how_to_calibrate(table, robot, chosen)} (or try --dry-run, which enables nothing)"
        )
    calibration = Calibration.read(chosen)
    check_matches(table, calibration)
    return calibration
