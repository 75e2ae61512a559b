"""The DIYRobot's description: the one file MuJoCo, Pinocchio and PlaCo all read."""

from pathlib import Path

URDF_PATH: Path = Path(__file__).resolve().parent / "diyrobot.urdf"
