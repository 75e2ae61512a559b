"""`kinrt-edge serve` as a user starts it: a process that serves, answers its health check, and stops cleanly on Ctrl-C;
options refused by name."""

from __future__ import annotations

import signal
import socket
import time
import urllib.request

from typer.testing import CliRunner

from kinrt_edge.cli import app


def test_serve_answers_then_stops_cleanly_on_ctrl_c(serve_process):
    with urllib.request.urlopen(serve_process.url.replace("ws://", "http://") + "/healthz", timeout=10) as response:
        assert (response.status, response.read()) == (200, b"OK\n")
    serve_process.proc.send_signal(signal.SIGINT)
    assert serve_process.proc.wait(timeout=30) == 0
    deadline = time.monotonic() + 10  # the fixture's reader thread drains the last lines after the exit
    while "stopped" not in (log := "".join(serve_process.stderr)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert "stopped (Ctrl-C)" in log and "Traceback" not in log


def test_a_taken_port_and_unknown_choices_are_refused_by_name(tiny_bundle):
    runner = CliRunner()
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = runner.invoke(app, ["serve", str(tiny_bundle), "--host", "127.0.0.1", "--port", str(port), "--threads", "1"])
    assert result.exit_code == 1 and f"cannot listen on 127.0.0.1:{port}" in result.output and "--port" in result.output
    result = runner.invoke(app, ["serve", "--protocol", "grpc"])
    assert result.exit_code == 2 and "openpi" in result.output and "diyrobot-tcp" in result.output
    result = runner.invoke(app, ["serve", "--units", "mm"])
    assert result.exit_code == 2 and "rad" in result.output and "deg" in result.output
    result = runner.invoke(app, ["serve", "/no/such/bundle"])
    assert result.exit_code == 1 and "not a bundle" in result.output
