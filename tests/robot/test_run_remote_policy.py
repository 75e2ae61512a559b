"""`kinrt-edge run --robot virtual --policy ws://...`: the executor, safety layer and bridge here, the inference in a
`kinrt-edge serve` process; the server killed mid-episode stops the robot at once, parks it and says why."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from kinrt_edge.cli import app
from kinrt_edge.robot.can_robot import CanRobot
from kinrt_edge.runtime.executor import ChunkExecutor

runner = CliRunner()


def run_cli(*args):
    return runner.invoke(app, ["run", *map(str, args)])


def run_remote(url: str, out, max_steps: int):
    """`kinrt-edge run --robot virtual --policy URL`, 10 actions per chunk."""
    return run_cli(
        "--robot",
        "virtual",
        "--policy",
        url,
        "--prompt",
        "press the button",
        "--max-steps",
        max_steps,
        "--actions-per-chunk",
        10,
        "--out",
        out,
    )


def test_a_virtual_robot_episode_with_the_policy_on_a_server(serve_process, tmp_path):
    url = serve_process.url
    out = tmp_path / "runs"
    result = run_remote(url, out, 20)
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "robot_episode0.json").read_text())
    assert summary["steps"] == 20 and summary["chunks"] == 2
    latency = summary["latency_ms"]  # the round trip is measured like local inference, and feeds the delay estimate
    assert latency["round_trip"]["p50"] >= latency["server_infer"]["p50"] > 0 and latency["infer"]["p50"] >= latency["round_trip"]["p50"]
    run_summary = json.loads((out / "summary.json").read_text())
    assert run_summary["policy_server"] == url and run_summary["bundle"] is None
    assert run_summary["bridge"]["shutdown"]["parked"] and "stopped_by" not in run_summary


@pytest.mark.parametrize("kill_at", [9, 15], ids=["request-in-flight-or-just-answered", "between-requests"])
def test_a_server_killed_mid_episode_stops_the_robot_at_once_and_parks_it(serve_process, tmp_path, monkeypatch, kill_at):
    proc, url = serve_process.proc, serve_process.url
    sent: list[np.ndarray] = []
    send, run_episode = CanRobot.send_targets, ChunkExecutor.run_episode
    in_episode = threading.Event()  # the approach's targets come first and are not the policy's

    def episode(self, *args, **kwargs):
        in_episode.set()
        return run_episode(self, *args, **kwargs)

    def spy(self, targets):  # the real send, recorded; the server dies right after the episode's kill_at-th target
        send(self, targets)
        if not in_episode.is_set():
            return
        sent.append(np.array(targets))
        if len(sent) == kill_at:
            proc.kill()
            proc.wait(timeout=30)
            time.sleep(0.3)  # the link's end reaches the client (the motors hold the last target meanwhile)

    monkeypatch.setattr(CanRobot, "send_targets", spy)
    monkeypatch.setattr(ChunkExecutor, "run_episode", episode)
    out = tmp_path / "runs"
    result = run_remote(url, out, 200)
    assert result.exit_code == 1
    assert len(sent) == kill_at  # not one target more after the failure: the bridge held the last, then parked
    assert f"policy server {url}" in result.output and "the robot was stopped" in result.output and "Traceback" not in result.output
    run_summary = json.loads((out / "summary.json").read_text())
    assert run_summary["stopped_by"].startswith("RemotePolicyError: policy server")
    shutdown = run_summary["bridge"]["shutdown"]
    assert shutdown["parked"] and shutdown["done"] and shutdown["reason"].startswith("RemotePolicyError")
    assert "parked and disabled" in result.output
    assert not (out / "robot_episode0.json").exists()  # the episode did not finish


def test_an_unreachable_server_is_refused_before_the_robot_opens(tmp_path):
    result = run_cli("--robot", "virtual", "--policy", "ws://127.0.0.1:9", "--prompt", "x", "--policy-timeout", "1", "--out", tmp_path)
    assert result.exit_code == 1 and "cannot connect to the policy server at ws://127.0.0.1:9" in result.output
    assert "opening" not in result.output and not (tmp_path / "summary.json").exists()
    result = run_cli("--sim", "--policy", "ws://127.0.0.1:9")
    assert result.exit_code == 1 and "--policy ws://HOST:PORT drives the robot" in result.output
