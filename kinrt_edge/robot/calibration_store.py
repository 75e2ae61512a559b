"""Where calibrations live, and which one a robot run uses.

``--robot diyrobot`` names the real DIYRobot: the shipped ``firmware_bridge/diyrobot.toml`` (unless
``--motors``), its channels (unless ``--channel``) and its calibration. A table's calibration is
``--calibration FILE``, else ``$KINRT_EDGE_CALIBRATION_DIR/<table stem>.toml``, else
``~/.config/kinrt-edge/calibration/<table stem>.toml``. The calibration found is checked against itself
and the table (``firmware_bridge.calibration``) and its limits against the URDF's, before anything opens.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from firmware_bridge.calibration import Calibration, check_matches
from firmware_bridge.motor_table import MotorTable
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.joints import GRIPPER_INDICES
from kinrt_edge.safety.robot_model import RobotModel, load_robot_model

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
    calibration = Calibration.read(chosen)  # refuses a file that contradicts its own readings
    check_matches(table, calibration)
    check_inside_urdf(calibration)
    return calibration


def check_inside_urdf(calibration: Calibration, model: RobotModel | None = None) -> None:
    """Refuse calibrated limits past the URDF's: the bridge knows no URDF, so the robot side checks (as for a table)."""
    model = model or load_robot_model()
    index = {name: i for i, name in enumerate(model.joint_names)}
    for j in calibration.joints:
        i = index.get(j.joint)
        if i is None:  # not an arm joint (the table check names one the URDF lacks)
            continue
        unit = "m" if i in GRIPPER_INDICES else "rad"
        lo, hi = float(model.lower[i]), float(model.upper[i])
        for field, value in (("lower", j.lower), ("upper", j.upper)):
            if not lo <= value <= hi:
                raise ConfigError(
                    f"{calibration.source}: {j.joint}.{field}: {value:g} {unit} lies outside the URDF's [{lo!r}, {hi!r}] {unit} "
                    f"({model.urdf_path.name}): a calibration may only narrow the robot's limits; make a new one with kinrt-edge calibrate"
                )
