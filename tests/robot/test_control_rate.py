"""The control rate is the robot's: the motor table's ``[bus] control_hz``, which ``--control-hz`` may repeat and a
bundle or a policy server must equal. Anything else is refused before the robot opens: the virtual motors'
own firmware is watched, and not one of them is ever enabled."""

from __future__ import annotations

import contextlib
from importlib import resources

import pytest
from typer.testing import CliRunner

from firmware_bridge.damiao.virtual import VirtualDamiaoMotor as VirtualMotor
from firmware_bridge.motor_table import MotorTable
from kinrt_edge.cli import app
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.robot.control_rate import resolve_control_hz
from kinrt_edge.runtime.policy import Policy
from kinrt_edge.serving.serve import ServeOptions, make_server
from kinrt_edge.serving.server_loop import BackgroundServer

runner = CliRunner()
SHIPPED = resources.files("firmware_bridge").joinpath("motors.toml").read_text()  # the default table: 20 Hz


def table_at(rate: float | None) -> MotorTable:
    """The shipped table with ``[bus] control_hz = rate`` (None: without the line)."""
    lines = [line for line in SHIPPED.splitlines() if not line.startswith("control_hz")]
    assert len(lines) == len(SHIPPED.splitlines()) - 1  # the shipped table says its rate
    if rate is not None:
        lines.insert(lines.index("[bus]") + 1, f"control_hz = {rate}")
    return MotorTable.from_toml("\n".join(lines) + "\n", source=f"motors-{rate}.toml")


# --- the rule, on real tables -------------------------------------------------------------------------------


def test_the_shipped_tables_say_their_rate():
    assert MotorTable.default().control_hz == 20.0
    diyrobot = resources.files("firmware_bridge").joinpath("diyrobot.toml")
    assert MotorTable.load(str(diyrobot)).control_hz == 20.0


def test_the_tables_rate_is_the_robots():
    table = table_at(20.0)
    assert resolve_control_hz(table, None, 20.0, "the bundle b", remote=False) == 20.0
    assert resolve_control_hz(table, 20.0, 20.0, "the policy server ws://x", remote=True) == 20.0  # repeated: fine
    with pytest.raises(
        ConfigError, match=r"--control-hz 10 differs from the robot's rate, 20 Hz \(\[bus\] control_hz in motors-20.0.toml\)"
    ):
        resolve_control_hz(table, 10.0, 10.0, "the bundle b", remote=False)  # even when the bundle agrees with it
    with pytest.raises(ConfigError, match=r"the bundle b runs at 30 Hz but the robot at 20 Hz \(\[bus\] control_hz in motors-20.0.toml\)"):
        resolve_control_hz(table, None, 30.0, "the bundle b", remote=False)
    with pytest.raises(ConfigError, match=r"the policy server ws://x runs at 10 Hz but the robot at 20 Hz"):
        resolve_control_hz(table, None, 10.0, "the policy server ws://x", remote=True)


def test_a_table_without_a_rate_takes_control_hz_or_a_local_bundles_never_a_servers():
    table = table_at(None)
    assert table.control_hz is None
    assert resolve_control_hz(table, None, 25.0, "the bundle b", remote=False) == 25.0  # trained for this robot
    assert resolve_control_hz(table, 25.0, 25.0, "the policy server ws://x", remote=True) == 25.0
    with pytest.raises(ConfigError, match=r"the policy server ws://x runs at 25 Hz but the robot at 10 Hz \(--control-hz\)"):
        resolve_control_hz(table, 10.0, 25.0, "the policy server ws://x", remote=True)
    with pytest.raises(
        ConfigError, match=r"sets no \[bus\] control_hz, and the rate of the policy server ws://x \(25 Hz\) is not the robot's"
    ):
        resolve_control_hz(table, None, 25.0, "the policy server ws://x", remote=True)
    with pytest.raises(ConfigError, match=r"--control-hz 500 is outside 1..200 Hz"):
        resolve_control_hz(table, 500.0, 500.0, "the bundle b", remote=False)


def test_a_table_rate_out_of_range_is_refused_when_read():
    from firmware_bridge.errors import MotorTableError

    for rate in (0.5, 1e6):
        with pytest.raises(MotorTableError, match=r"control_hz"):
            table_at(rate)


# --- end to end: `kinrt-edge run --robot virtual`, the firmware watched --------------------------------------


@pytest.fixture
def enabled(monkeypatch) -> set[str]:
    """The joints whose virtual (Damiao) motor firmware was ever enabled: the real firmware, watched frame by frame."""
    joints: set[str] = set()
    handle = VirtualMotor.handle

    def watched(self, arbitration_id, data, now):
        reply = handle(self, arbitration_id, data, now)
        if self.enabled:
            joints.add(self.spec.joint)
        return reply

    monkeypatch.setattr(VirtualMotor, "handle", watched)
    return joints


def run_cli(*args):
    return runner.invoke(app, ["run", "--robot", "virtual", "--prompt", "press the button", "--threads", "1", *map(str, args)])


def assert_refused(result, enabled: set[str], out, *phrases: str) -> None:
    """One clear error, before "opening": no motor enabled, nothing written."""
    assert result.exit_code == 1, result.output
    text = " ".join(result.output.split())  # rich wraps long lines
    for phrase in phrases:
        assert phrase in text, result.output
    assert "opening" not in text and "Traceback" not in text
    assert enabled == set() and not (out / "summary.json").exists()


def test_control_hz_other_than_the_tables_is_refused_before_opening(tiny_bundle, tmp_path, enabled):
    out = tmp_path / "runs"
    result = run_cli("--bundle", tiny_bundle, "--control-hz", 10, "--max-steps", 5, "--out", out)
    assert_refused(result, enabled, out, "--control-hz 10 differs from the robot's rate, 20 Hz ([bus] control_hz in", "motors.toml")


def test_a_bundle_at_another_rate_than_the_tables_is_refused_before_opening(tiny_bundle, tmp_path, enabled):
    table = tmp_path / "motors25.toml"
    table.write_text(SHIPPED.replace("control_hz = 20.0", "control_hz = 25.0"))
    out = tmp_path / "runs"
    result = run_cli("--bundle", tiny_bundle, "--motors", table, "--max-steps", 5, "--out", out)
    assert_refused(result, enabled, out, "runs at 20 Hz but the robot at 25 Hz ([bus] control_hz in", "motors25.toml")


def test_the_tables_rate_runs_and_enables_the_motors(tiny_bundle, tmp_path, enabled):
    """The contrast: --control-hz equal to the table's is taken, and the watch sees every motor enabled."""
    out = tmp_path / "runs"
    result = run_cli("--bundle", tiny_bundle, "--control-hz", 20, "--max-steps", 5, "--actions-per-chunk", 5, "--out", out)
    assert result.exit_code == 0, result.output
    assert "opening (motors enabled) at 20 Hz" in result.output
    assert enabled == {m.joint for m in MotorTable.default().motors}


@contextlib.contextmanager
def server_saying(tiny_bundle, **metadata):
    """A real `kinrt-edge serve` of the tiny bundle on the loopback whose metadata says ``metadata``; its URL."""
    server = make_server(Policy.load(tiny_bundle, threads=1), ServeOptions(host="127.0.0.1", port=0))
    server.service.metadata = {**server.service.metadata, **metadata}
    try:
        with BackgroundServer(server) as running:
            yield f"ws://127.0.0.1:{running.port}"
    finally:
        server.service.close()


@pytest.mark.parametrize(
    "rate, phrase",
    [
        (2.0, "sent metadata control_hz = 2.0: expected a number in 10..1000 Hz"),  # ran 20 Hz bounds at 2 Hz
        (1e6, "sent metadata control_hz = 1000000.0: expected a number in 10..1000 Hz"),  # hung in MotorBus.enable
        (10.0, "runs at 10 Hz but the robot at 20 Hz ([bus] control_hz in"),  # a plausible rate, not this robot's
    ],
    ids=["2Hz", "1e6Hz", "10Hz"],
)
def test_a_server_at_another_rate_is_refused_before_opening(tiny_bundle, tmp_path, enabled, rate, phrase):
    out = tmp_path / "runs"
    with server_saying(tiny_bundle, control_hz=rate) as url:
        result = run_cli("--policy", url, "--max-steps", 5, "--out", out)
    assert_refused(result, enabled, out, url, phrase)
