"""A fault, a stale camera or Ctrl-C during the approach is handled as at any other moment: the run stops with
one clear reason, no episode starts, and the bridge parks and disables every motor.

The run is `kinrt-edge run --robot virtual` as a user starts it; the robot it opens is watched (its ``send_targets``
counted), and after a few approach steps the real event is made to happen: a virtual motor latches a fault, every
camera's capture stalls, or the interrupt a Ctrl-C raises in the main thread arrives."""

import json
import re

import pytest
from typer.testing import CliRunner

from firmware_bridge.damiao.frames import MotorState
from kinrt_edge.cli import app
from kinrt_edge.robot import can_robot

STEPS_BEFORE = 5  # approach targets sent before the event (from rest the approach takes ~30)


class DuringApproach:
    """Runs ``event(robot)`` once, after STEPS_BEFORE targets went out through the robot `run` opened."""

    def __init__(self, monkeypatch, event):
        self.event, self.sent, self.robot = event, 0, None
        real_open = can_robot.CanRobot.open.__func__
        real_send = can_robot.CanRobot.send_targets

        def open_and_watch(cls, *args, **kwargs):
            self.robot = real_open(cls, *args, **kwargs)
            return self.robot

        def send_and_count(robot, targets):
            self.sent += 1
            if self.sent == STEPS_BEFORE:
                self.event(robot)
            return real_send(robot, targets)

        monkeypatch.setattr(can_robot.CanRobot, "open", classmethod(open_and_watch))
        monkeypatch.setattr(can_robot.CanRobot, "send_targets", send_and_count)


def fault(robot):
    robot.firmware.inject_fault("left_joint3", MotorState.OVERCURRENT)


def stall_cameras(robot):
    for camera in robot.cameras.cameras.values():
        camera.source.stall()


def ctrl_c(robot):
    raise KeyboardInterrupt


@pytest.mark.parametrize(
    "event, reason",
    [(fault, r"left_joint3.*OVERCURRENT"), (stall_cameras, r"no camera frame fresher than"), (ctrl_c, r"interrupted \(Ctrl-C\)")],
    ids=["motor fault", "stale cameras", "ctrl-c"],
)
def test_an_event_during_the_approach_stops_the_run_and_parks(event, reason, tmp_path, monkeypatch):
    watch = DuringApproach(monkeypatch, event)
    out = tmp_path / "runs"
    args = ["run", "--robot", "virtual", "--task", "pick_box", "--max-steps", "20", "--out", str(out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code != 0 and "Traceback" not in result.output
    summary = json.loads((out / "summary.json").read_text())
    assert re.search(reason, summary["stopped_by"]), summary["stopped_by"]
    assert not (out / "robot_episode0.json").exists()  # the policy never ran
    assert STEPS_BEFORE <= watch.sent < 30  # stopped during the approach, not after it
    shutdown = summary["bridge"]["shutdown"]
    assert shutdown["done"] and (shutdown["parked"] or shutdown["damped"])
    assert set(watch.robot.firmware.states().values()) <= {MotorState.DISABLED, MotorState.OVERCURRENT}
    assert MotorState.DISABLED in set(watch.robot.firmware.states().values())
