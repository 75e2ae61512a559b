"""Every robot test must close its cameras, control thread and CAN buses."""

import pytest


@pytest.fixture(autouse=True)
def no_leaks(no_can_leaks):
    """Every test here must close its buses and threads (fixture in tests/conftest.py)."""
    yield


@pytest.fixture(autouse=True)
def calibration_dir(tmp_path, monkeypatch):
    """Default calibrations go to a folder of the test's own, never the user's ~/.config."""
    folder = tmp_path / "calibration"
    monkeypatch.setenv("KINRT_EDGE_CALIBRATION_DIR", str(folder))
    return folder


@pytest.fixture(scope="session")
def diyrobot_calibration(tmp_path_factory):
    """A calibration of the virtual DIYRobot made the way a user makes one (short timers), once per session."""
    from firmware_bridge.calibration import Calibration
    from kinrt_edge.robot.calibrate import CalibrateOptions, run_calibration
    from kinrt_edge.robot.calibration_store import robot_table_path

    path = tmp_path_factory.mktemp("calibration") / "diyrobot.toml"
    options = CalibrateOptions("virtual", motors=robot_table_path("diyrobot", None), seconds=1.0, rest_seconds=0.2, output=path)
    run_calibration(options)
    return Calibration.read(path)
