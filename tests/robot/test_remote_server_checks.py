"""A policy server that misbehaves, on the loopback, against `run --robot virtual --policy ws://...`: every field it
sends in its metadata or its replies is checked, and a wrong one is one ConfigError naming the field and the value,
before a motor is enabled; the control rate is the robot's (the motor table's), never the server's."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
from rich.console import Console

from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.joints import JOINT_NAMES
from kinrt_edge.robot.can_robot import CanRobot
from kinrt_edge.robot.run import RobotRunOptions, run_robot
from kinrt_edge.runtime.chunk_execution import ChunkExecution
from kinrt_edge.runtime.policy import Policy
from kinrt_edge.serving.serve import ServeOptions, make_server
from kinrt_edge.serving.server_loop import BackgroundServer

SWAPPED = [JOINT_NAMES[1], JOINT_NAMES[0], *JOINT_NAMES[2:]]


@pytest.fixture(scope="module")
def tiny_policy(tiny_bundle) -> Policy:
    return Policy.load(tiny_bundle, threads=1)


@contextlib.contextmanager
def misbehaving(policy, metadata: dict | None = None, reply: dict | None = None, from_reply: int = 1, drop: tuple = ()):
    """A real `kinrt-edge serve` of ``policy`` on 127.0.0.1 whose metadata has ``metadata`` merged in and the fields
    ``drop`` left out, and whose replies from the ``from_reply``-th on have ``reply`` merged in; yields its URL."""
    server = make_server(policy, ServeOptions(host="127.0.0.1", port=0))
    service = server.service
    service.metadata = {k: v for k, v in {**service.metadata, **(metadata or {})}.items() if k not in drop}
    if reply:
        infer, served = service.infer, []

        def tampered(obs, submitted=None):
            out = infer(obs, submitted)
            served.append(1)
            return {**out, **reply} if len(served) >= from_reply else out

        service.infer = tampered
    try:
        with BackgroundServer(server) as running:
            yield f"ws://127.0.0.1:{running.port}"
    finally:
        service.close()


@pytest.fixture
def opened(monkeypatch) -> list:
    """Every CanRobot.open call (the real one runs): the moment motors are enabled."""
    calls: list = []
    real = CanRobot.open.__func__

    def spy(cls, *args, **kwargs):
        calls.append(args)
        return real(cls, *args, **kwargs)

    monkeypatch.setattr(CanRobot, "open", classmethod(spy))
    return calls


def run(url: str | None, tmp_path, bundle=None, output: io.StringIO | None = None, **options) -> list[dict]:
    """`run --robot virtual --policy URL` (None: the bundle here), 10 actions per chunk; its console to ``output``."""
    console = Console(file=output or io.StringIO(), width=400)
    defaults = dict(robot="virtual", prompt="press the button", policy=url, max_steps=10, chunks=ChunkExecution(actions_per_chunk=10))
    return run_robot(bundle, RobotRunOptions(**{**defaults, "out_dir": tmp_path / "runs", "policy_timeout_s": 10.0, **options}), console)


def refused(url: str | None, tmp_path, opened: list, match: str, **options) -> str:
    """run_robot refuses with one ConfigError matching ``match`` before a motor is enabled; its message."""
    output = io.StringIO()
    with pytest.raises(ConfigError, match=match) as err:
        run(url, tmp_path, output=output, **options)
    assert opened == [] and "opening" not in output.getvalue()  # nothing enabled
    assert not (tmp_path / "runs" / "summary.json").exists()
    return str(err.value)


BAD_METADATA = [
    ("control_hz", "abc"),
    ("control_hz", 2.0),  # ran 20 Hz bounds at 2 Hz: a 0.64 rad setpoint jump
    ("control_hz", 1e6),  # hung in MotorBus.enable (a ramp of 500,000 cycles)
    ("control_hz", True),
    ("horizon", 0),
    ("horizon", 2.5),
    ("image_size", -5),
    ("image_size", 4),
    ("image_size", 5000),  # 1.8 GB of frames on the robot computer
    ("action_dim", 3),
    ("robot_dim", 7),
    ("rtc", "garbage"),
    ("rtc", {"method": "prefix_conditioning", "max_delay": 500}),
    ("joint_names", SWAPPED),
    ("joint_names", [*JOINT_NAMES[:-1], "tail"]),
    ("joint_names", "left_joint1"),
    ("camera_names", ["base_0_rgb", "top_down"]),
    ("camera_names", []),
    ("units", "furlongs"),
    ("task_prompts", ["press"]),
]


@pytest.mark.parametrize("name, value", BAD_METADATA, ids=[f"{n}={v!r}"[:40] for n, v in BAD_METADATA])
def test_bad_metadata_is_refused_before_any_motor_is_enabled(tiny_policy, tmp_path, opened, name, value):
    with misbehaving(tiny_policy, metadata={name: value}) as url:
        message = refused(url, tmp_path, opened, rf"sent metadata {name}\b")
    assert url in message and "expected" in message and "Traceback" not in message


def test_joints_in_another_order_are_named_as_such(tiny_policy, tmp_path, opened):
    with misbehaving(tiny_policy, metadata={"joint_names": SWAPPED}) as url:
        refused(url, tmp_path, opened, r"joint_names = \['left_joint2', 'left_joint1'.*the same joints in another order")


def test_metadata_without_a_field_is_refused_before_any_motor_is_enabled(tiny_policy, tmp_path, opened):
    with misbehaving(tiny_policy, drop=("units", "horizon")) as url:  # an older or foreign server
        refused(url, tmp_path, opened, r"sent metadata without \['horizon', 'units'\]: expected each of")


BAD_REPLIES = [
    ("expert", "x"),
    ("expert", 99),  # the tiny model has 4 experts (its router_probs say so)
    ("expert", None),
    ("router_probs", "abc"),
    ("router_probs", [[0.5, 0.5]]),
    ("server_timing", {"infer_ms": "fast"}),
    ("server_timing", {"infer_ms": -3.0}),
    ("server_timing", "slow"),
    ("actions", np.zeros((3, 14), np.float32)),  # the metadata says a horizon of 50
    ("actions", np.zeros((50, 7), np.float32)),
    ("actions", np.full((50, 14), np.nan, np.float32)),
    ("actions", "up"),
]


@pytest.mark.parametrize("name, value", BAD_REPLIES, ids=[f"{n}={v!r}"[:40] for n, v in BAD_REPLIES])
def test_a_bad_first_reply_is_refused_before_any_motor_is_enabled(tiny_policy, tmp_path, opened, name, value):
    with misbehaving(tiny_policy, reply={name: value}) as url:
        refused(url, tmp_path, opened, rf"sent a reply with {name}\b")


def test_a_plain_openpi_servers_replies_are_checked_too(tiny_policy, tiny_bundle, tmp_path, opened):
    server = make_server(tiny_policy, ServeOptions(host="127.0.0.1", port=0))
    server.service.metadata = {}  # a plain openpi server sends none: the bundle given says the rest
    infer = server.service.infer
    server.service.infer = lambda obs, submitted=None: {**infer(obs, submitted), "expert": "x"}
    try:
        with BackgroundServer(server) as running:
            refused(f"ws://127.0.0.1:{running.port}", tmp_path, opened, r"sent a reply with expert = 'x'", bundle=tiny_bundle)
    finally:
        server.service.close()


def test_a_bad_reply_mid_run_stops_and_parks_the_robot(tiny_policy, tmp_path, opened):
    with misbehaving(tiny_policy, reply={"expert": "x"}, from_reply=3) as url:  # the check's and the first chunk are fine
        with pytest.raises(ConfigError, match=r"sent a reply with expert = 'x'"):
            run(url, tmp_path, max_steps=100)
    assert len(opened) == 1
    run_summary = json.loads((tmp_path / "runs" / "summary.json").read_text())
    assert run_summary["stopped_by"].startswith("ConfigError: the policy server") and run_summary["bridge"]["shutdown"]["parked"]


def test_a_server_rate_other_than_the_robots_is_refused(tiny_policy, tmp_path, opened):
    with misbehaving(tiny_policy, metadata={"control_hz": 30.0}) as url:  # a plausible rate, but not this robot's
        message = refused(url, tmp_path, opened, r"the policy server ws://\S+ runs at 30 Hz but the robot at 20 Hz")
    assert "[bus] control_hz in" in message and "motors.toml" in message


def test_control_hz_other_than_the_tables_is_refused(tiny_policy, tiny_bundle, tmp_path, opened):
    with misbehaving(tiny_policy) as url:
        refused(url, tmp_path, opened, r"--control-hz 25 differs from the robot's rate, 20 Hz \(\[bus\] control_hz in", control_hz=25.0)
    refused(None, tmp_path, opened, r"--control-hz 25 differs from the robot's rate, 20 Hz", bundle=tiny_bundle, control_hz=25.0)


@pytest.fixture
def table_without_rate(tmp_path):
    from importlib import resources

    shipped = resources.files("firmware_bridge").joinpath("motors.toml").read_text()  # the default table
    lines = [line for line in shipped.splitlines() if not line.startswith("control_hz")]
    assert len(lines) == len(shipped.splitlines()) - 1
    path = tmp_path / "motors.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_table_without_a_rate_never_takes_the_servers_alone(tiny_policy, tmp_path, opened, table_without_rate):
    with misbehaving(tiny_policy) as url:
        refused(
            url,
            tmp_path,
            opened,
            r"sets no \[bus\] control_hz.*set \[bus\] control_hz in the table or give --control-hz",
            motors=table_without_rate,
        )
        output = io.StringIO()
        summaries = run(url, tmp_path, output=output, motors=table_without_rate, control_hz=20.0, dry_run=True)
    assert "opening (dry run, motors stay disabled) at 20 Hz" in output.getvalue() and summaries[0]["steps"] == 10
