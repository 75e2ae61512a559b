"""`serve --api-key` (or $KINRT_EDGE_API_KEY): openpi's `Authorization: Api-Key KEY` handshake header, the TCP
protocol's first message, `run --policy ... --api-key`, and the default bind on 127.0.0.1 (openpi-client's own
`api_key=` is in test_openpi_client.py)."""

from __future__ import annotations

import http.client
import json
import os
import re
import socket
import struct
import subprocess
import sys
import threading

import pytest
import websockets
from serving_helpers import aloha_request, serving
from test_tcp_server import TcpClient
from typer.testing import CliRunner
from websockets.sync.client import connect

from kinrt_edge.cli import app
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.runtime.msgpack_numpy import packb, unpackb
from kinrt_edge.serving.serve import ServeOptions, make_server

KEY = "s3cret-Key_0123456789"
runner = CliRunner()


def open_ws(port: int, headers=None):
    return connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, proxy=None, open_timeout=10, additional_headers=headers)


def handshake(port: int, headers=None) -> int:
    """The HTTP status of a handshake with ``headers``: 101 once the websocket is open and the metadata came, else the refusal's."""
    try:
        ws = open_ws(port, headers)
    except websockets.InvalidStatus as refused:
        return refused.response.status_code
    with ws:
        assert unpackb(ws.recv(timeout=10))["server"] == "kinrt-edge"
    return 101


def test_a_websocket_handshake_without_the_key_is_refused_with_401_and_the_server_goes_on(tiny_policy):
    with serving(tiny_policy, api_key=KEY) as port:
        assert handshake(port) == 401
        assert handshake(port, {"Authorization": "Api-Key wrong-key"}) == 401
        assert handshake(port, {"Authorization": f"Api-Key {KEY}x"}) == 401  # a longer key that starts with this one
        assert handshake(port, {"Authorization": f"Bearer {KEY}"}) == 401  # the key under another scheme
        assert handshake(port, [("Authorization", "Api-Key wrong"), ("Authorization", f"Api-Key {KEY}")]) == 401  # two of them
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)  # the health check needs no key
        conn.request("GET", "/healthz")
        assert conn.getresponse().status == 200
        conn.close()
        assert handshake(port, {"Authorization": f"api-key {KEY}"}) == 101  # HTTP's schemes are case-insensitive
        with open_ws(port, {"Authorization": f"Api-Key {KEY}"}) as ws:
            ws.recv(timeout=10)  # the metadata
            ws.send(packb(aloha_request(tiny_policy, 0, seed=1)))
            reply = unpackb(ws.recv(timeout=30))
        assert reply["actions"].shape == (tiny_policy.manifest.horizon, 14)


def test_without_a_key_the_server_takes_any_handshake(tiny_policy):
    with serving(tiny_policy) as port:
        assert handshake(port) == 101 and handshake(port, {"Authorization": "Api-Key anything"}) == 101


def test_the_tcp_protocol_takes_the_key_in_its_first_message(tiny_policy):
    with serving(tiny_policy, protocol="diyrobot-tcp", api_key=KEY) as port:
        for first in ({"cmd": "ping"}, {"cmd": "auth", "api_key": "wrong"}, {"cmd": "auth"}, {"cmd": "auth", "api_key": [KEY]}):
            client = TcpClient(port)
            reply = client.ask(first)
            assert reply["ok"] is False and '{"cmd": "auth", "api_key": "..."} first' in reply["error"], first
            assert client.read() is None  # closed
            client.close()
        client = TcpClient(port)  # not JSON
        client.send_raw(struct.pack(">I", 5) + b"hello")
        assert client.read()["ok"] is False and client.read() is None
        client.close()
        client = TcpClient(port)  # before the key, a large frame is refused unread
        client.send_raw(struct.pack(">I", 1 << 20))
        reply = client.read()
        assert reply["ok"] is False and "limit of 65536" in reply["error"] and "api_key" in reply["error"]
        assert client.read() is None
        client.close()
        client = TcpClient(port)
        assert client.ask({"cmd": "auth", "api_key": KEY}) == {"ok": True}
        assert client.ask({"cmd": "ping"}) == {"ok": True}
        assert client.ask({"cmd": "metadata"})["metadata"]["server"] == "kinrt-edge"
        assert client.ask({"cmd": "auth", "api_key": "wrong"})["ok"] is False  # a wrong key later: refused, the connection goes on
        assert client.ask({"cmd": "ping"}) == {"ok": True}
        client.close()
    with serving(tiny_policy, protocol="diyrobot-tcp") as port:  # one client for both: auth on a server without a key
        client = TcpClient(port)
        assert client.ask({"cmd": "auth", "api_key": "anything"}) == {"ok": True}
        assert client.ask({"cmd": "ping"}) == {"ok": True}
        client.close()


def test_a_key_that_cannot_travel_in_a_header_is_refused_without_showing_it(tiny_policy):
    for bad in ("", "two words", "clé"):
        with pytest.raises(ConfigError, match=r"--api-key \(or \$KINRT_EDGE_API_KEY\): expected visible ASCII") as err:
            make_server(tiny_policy, ServeOptions(port=0, api_key=bad))
        assert not bad or bad not in str(err.value)


def test_serve_binds_127_0_0_1_by_default_and_reads_the_key_from_the_environment(tiny_bundle):
    cmd = [sys.executable, "-m", "kinrt_edge.cli", "serve", str(tiny_bundle), "--port", "0", "--threads", "1"]
    env = {**os.environ, "KINRT_EDGE_API_KEY": KEY}
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env)
    watchdog = threading.Timer(120, proc.kill)  # a server that never says it listens must not hang the suite
    watchdog.start()
    lines = []
    try:
        while not any("Ctrl-C stops" in line for line in lines) and (line := proc.stderr.readline()):
            lines.append(line)
        log = "".join(lines)
        match = re.search(r"on ws://([\d.]+):(\d+) \(openpi, API key required\)", log)
        assert match, log
        assert match.group(1) == "127.0.0.1" and "warning" not in log
        port = int(match.group(2))
        assert handshake(port) == 401 and handshake(port, {"Authorization": f"Api-Key {KEY}"}) == 101
    finally:
        watchdog.cancel()
        proc.kill()
        proc.wait(timeout=30)
    assert ServeOptions().host == "127.0.0.1"


def test_serving_on_every_interface_without_a_key_warns(tiny_bundle):
    # the port is taken on the loopback, so 0.0.0.0 fails to bind: the warning is printed, nothing is ever exposed
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = str(taken.getsockname()[1])
        serve = ["serve", str(tiny_bundle), "--port", port, "--threads", "1"]
        exposed = runner.invoke(app, [*serve, "--host", "0.0.0.0"], env={"KINRT_EDGE_API_KEY": None})
        keyed = runner.invoke(app, [*serve, "--host", "0.0.0.0", "--api-key", KEY])
        local = runner.invoke(app, [*serve], env={"KINRT_EDGE_API_KEY": None})
    assert exposed.exit_code == 1 and f"cannot listen on 0.0.0.0:{port}" in exposed.output
    assert "warning: serving on 0.0.0.0 without an API key" in exposed.output and "--api-key KEY" in exposed.output
    assert keyed.exit_code == 1 and "cannot listen" in keyed.output and "warning" not in keyed.output
    assert local.exit_code == 1 and f"cannot listen on 127.0.0.1:{port}" in local.output and "warning" not in local.output


def run_remote(port: int, out, *extra, env=None):
    """`kinrt-edge run --robot virtual --policy ws://127.0.0.1:PORT ...`, one chunk."""
    args = ["run", "--robot", "virtual", "--policy", f"ws://127.0.0.1:{port}", "--prompt", "press the button"]
    args += ["--max-steps", "5", "--actions-per-chunk", "5", "--out", str(out), *extra]
    return runner.invoke(app, args, env={"KINRT_EDGE_API_KEY": None, **(env or {})})


def test_run_with_the_policy_on_a_keyed_server_sends_the_key(tiny_policy, tmp_path):
    with serving(tiny_policy, api_key=KEY) as port:
        without = run_remote(port, tmp_path / "without")
        wrong = run_remote(port, tmp_path / "wrong", "--api-key", "wrong-key")
        flag = run_remote(port, tmp_path / "flag", "--api-key", KEY)
        from_env = run_remote(port, tmp_path / "env", env={"KINRT_EDGE_API_KEY": KEY})
    for refused, why in ((without, "needs an API key (HTTP 401)"), (wrong, "refused the API key it was sent (HTTP 401)")):
        assert refused.exit_code == 1 and f"the policy server at ws://127.0.0.1:{port} {why}" in refused.output, refused.output
        assert "--api-key KEY" in refused.output and "Traceback" not in refused.output
        assert "opening" not in refused.output  # before the robot opens
    assert "wrong-key" not in wrong.output
    for ran, out in ((flag, tmp_path / "flag"), (from_env, tmp_path / "env")):
        assert ran.exit_code == 0, ran.output
        assert json.loads((out / "robot_episode0.json").read_text())["steps"] == 5
