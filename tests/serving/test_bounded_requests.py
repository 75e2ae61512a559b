"""Bombs sent to `kinrt-edge serve` on the loopback: each is refused by its header, shape or size before
anything is decoded, with one error reply; its connection and the server go on, a request being checked delays no
other client, and a client sending fast is read no faster than its byte rate. The bombs are the benchmark's
(studies/bomb_bench.py)."""

from __future__ import annotations

import base64
import json
import os
import threading
import time

import cv2
import numpy as np
import pytest
import websockets
from hypothesis import given, settings
from hypothesis import strategies as st
from serving_helpers import serving

from kinrt_edge.core.errors import ObservationError
from kinrt_edge.runtime.msgpack_numpy import packb
from kinrt_edge.serving import service as service_module
from kinrt_edge.serving import tcp_server, websocket_server
from kinrt_edge.serving.diyrobot_wire import HEADER, frame
from kinrt_edge.serving.image_header import image_size
from kinrt_edge.serving.json_bounds import LONG_STRING, MAX_JSON_DEPTH, check_json_bounds, loads_bounded
from kinrt_edge.serving.read_budget import DEFAULT_MAX_MESSAGE_BYTES, ReadBudget
from studies.bomb_bench import CLIENTS, good_obs, jpeg_bomb, openpi_bombs, png_bomb, tcp_bombs

TCP_REFUSALS = {
    "PNG 20000x20000": "a 20000x20000 image file; each side must be 1 to 4096 (refused before decoding)",
    "JPEG 20000x20000": "a 20000x20000 image file",
    "57 MiB list as state": "more than 100000 JSON separators",
    "JSON 50,000 deep": "more than 100000 JSON separators",
    "56 MiB of base64 as state": "state: an array of shape (14,) and dtype float32 needs 56 bytes, got 44040192",
    "shape [0, 2**70]": "state: an array of shape (0, 1180591620717411303424) is over",
    "70-dimension shape": "state: an array of 70 dimensions; at most 8",
}
OPENPI_REFUSALS = {
    "57 MiB list as state": "a list or map of more than 65536 items",
    "msgpack 50,000 deep": "nested too deep",
    "70-dimension shape": "an array of 70 dimensions",
    "image 20000x20000 declared": "an array of shape (20000, 20000, 3) is over",
}


@pytest.mark.parametrize("ext, flags", [(".png", []), (".jpg", []), (".jpg", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])])
def test_image_headers_give_the_size_opencv_decodes(ext, flags):
    for width, height in ((1, 1), (64, 48), (333, 1001)):
        ok, data = cv2.imencode(ext, np.zeros((height, width, 3), np.uint8), flags)
        assert ok and image_size(data.tobytes()) == (width, height)
        assert image_size(data.tobytes()[:10]) is None  # cut short: no size, never a guess


def test_bomb_headers_declare_their_size_and_other_bytes_none():
    assert image_size(png_bomb()) == (20000, 20000) and image_size(jpeg_bomb()) == (20000, 20000)
    assert image_size(png_bomb(300, 200, 100)) == (300, 200)
    assert cv2.imdecode(np.frombuffer(png_bomb(300, 200, 100), np.uint8), cv2.IMREAD_COLOR).shape == (200, 300, 3)  # a real PNG
    for data in (b"", b"GIF89a", b"\xff\xd8\xff\xda\x00\x02", b"\xff\xd8" + b"\x00" * 20):
        assert image_size(data) is None


def test_json_depth_counts_brackets_outside_strings_only():
    deep = lambda n: ("[" * n + "]" * n).encode()
    check_json_bounds(deep(MAX_JSON_DEPTH))
    with pytest.raises(ObservationError, match=f"nests deeper than {MAX_JSON_DEPTH}"):
        check_json_bounds(deep(MAX_JSON_DEPTH + 1))
    check_json_bounds(json.dumps({"prompt": "[" * 100 + '\\"' + "{" * 100, "x": ["\\", "]"]}).encode())
    with pytest.raises(ObservationError, match="nests deeper"):  # an escaped quote does not end the string, a real one does
        check_json_bounds(('{"a": "\\\\", "b": ' + "[" * 40 + "]" * 40 + "}").encode())


@settings(max_examples=60, deadline=None)
@given(
    value=st.recursive(
        st.none() | st.booleans() | st.integers() | st.text(max_size=5),
        lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=4),
        max_leaves=12,
    ),
    sizes=st.lists(st.sampled_from([0, 10, LONG_STRING, LONG_STRING + 1, 3 * LONG_STRING]), max_size=3),
)
def test_long_strings_come_back_as_views_of_the_message_and_the_rest_as_json_loads_reads_it(value, sizes):
    longs = [base64.b64encode(bytes([i]) * n).decode() for i, n in enumerate(sizes)]
    body = json.dumps({"value": value, "longs": longs}).encode()
    parsed = loads_bounded(body)
    assert parsed["value"] == value
    for text, got in zip(longs, parsed["longs"]):
        assert bytes(got) == text.encode() if isinstance(got, memoryview) else got == text
        assert isinstance(got, memoryview) == (len(text) > LONG_STRING)
    with pytest.raises(ObservationError, match="long strings carry base64 only"):
        loads_bounded(json.dumps({"prompt": "\n" * LONG_STRING}).encode())


def _refused_each(protocol: str, bombs: dict, refusals: dict, port: int, obs: dict) -> None:
    client = CLIENTS[protocol](port)
    try:
        for name, bomb in bombs.items():
            reply = client.ask_raw(bomb)
            error = reply["error"] if isinstance(reply, dict) and reply.get("ok") is False else reply
            assert isinstance(error, str) and refusals[name] in error and "Traceback" not in error, (name, reply)
            assert client.ping()  # the same connection goes on
        assert client.infer(obs)
    finally:
        client.close()


# A server that takes the 57 MiB bombs in (a user may raise --max-message-mib), so the checks behind the size limit
# are the ones refusing them, and fast enough that refusals do not wait for the byte rate.
CHECKS_ONLY = {"max_message_bytes": 64 << 20, "read_bytes_per_s": float(1 << 40)}


def test_tcp_bombs_each_get_one_error_reply_and_the_connection_goes_on(tiny_policy):
    obs = good_obs(tiny_policy)
    body = b'{"cmd": "ping", "x": ' + b"[" * (MAX_JSON_DEPTH + 1) + b"]" * (MAX_JSON_DEPTH + 1) + b"}"
    bombs = tcp_bombs(obs) | {"JSON 33 deep": HEADER.pack(len(body)) + body}
    with serving(tiny_policy, protocol="diyrobot-tcp", **CHECKS_ONLY) as port:
        _refused_each("diyrobot-tcp", bombs, TCP_REFUSALS | {"JSON 33 deep": "nests deeper than 32"}, port, obs)


def test_openpi_bombs_each_get_one_error_reply_and_the_connection_goes_on(tiny_policy):
    obs = good_obs(tiny_policy)
    with serving(tiny_policy, **CHECKS_ONLY) as port:
        _refused_each("openpi", openpi_bombs(obs), OPENPI_REFUSALS, port, obs)


@pytest.mark.parametrize("protocol", ["diyrobot-tcp", "openpi"])
def test_by_default_the_57_mib_bombs_are_refused_at_their_header(tiny_policy, protocol):
    """Over the default size limit: the TCP protocol answers at the header and its connection goes on; the websocket
    one closes the connection with 1009 ("message too big"), as websockets does; the server serves the next client."""
    obs = good_obs(tiny_policy)
    bomb = (tcp_bombs if protocol == "diyrobot-tcp" else openpi_bombs)(obs)["57 MiB list as state"]
    assert len(bomb) > DEFAULT_MAX_MESSAGE_BYTES
    with serving(tiny_policy, protocol=protocol) as port:
        client = CLIENTS[protocol](port)
        try:
            if protocol == "diyrobot-tcp":
                reply = client.ask_raw(bomb)
                assert reply["ok"] is False and f"over this server's limit of {DEFAULT_MAX_MESSAGE_BYTES}" in reply["error"]
                assert client.ping() and client.infer(obs)  # the same connection
            else:
                with pytest.raises(websockets.ConnectionClosed) as closed:
                    client.ask_raw(bomb)
                assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
        finally:
            client.close()
        other = CLIENTS[protocol](port)
        assert other.ping() and other.infer(obs)
        other.close()


def test_a_read_budget_spends_its_burst_at_once_then_waits_for_the_rate():
    budget = ReadBudget(bytes_per_s=1 << 20, burst=1 << 18)
    assert budget.delay_for(1 << 17) == 0 and budget.delay_for(1 << 17) == 0  # one burst, read at once
    assert 0.45 < budget.delay_for(1 << 19) <= 0.5  # half a MiB past it, at 1 MiB/s (time passes: never more)
    assert budget.refuse() > 0.7  # a refused message costs a whole burst more
    for rate, burst in ((0, 1), (1, 0), (-1, 5)):
        with pytest.raises(ValueError, match="positive rate and burst"):
            ReadBudget(rate, burst)


@pytest.mark.parametrize("protocol", ["diyrobot-tcp", "openpi"])
def test_a_client_sending_refused_messages_back_to_back_is_slowed_to_its_byte_rate(tiny_policy, protocol):
    """Each refused message costs its connection one burst (256 KiB at 2 MiB/s: 1/8 s), paid in the reading of a later
    message (the next one on TCP, the one after on the websocket, whose next message may already be read): the first
    spends the burst the connection starts with, so the replies to 8 sent back to back take at least 4/8 s however fast
    the client and the machine; another client is served all the while."""
    obs = good_obs(tiny_policy)
    bad = frame({"cmd": "predict"}) if protocol == "diyrobot-tcp" else b"\xc1"  # no obs / not msgpack
    with serving(tiny_policy, protocol=protocol, max_message_bytes=1 << 18, read_bytes_per_s=2.0 * (1 << 20)) as port:
        fast, other = CLIENTS[protocol](port), CLIENTS[protocol](port)
        try:
            start = time.perf_counter()
            for _ in range(8):
                assert fast.refused(bad)
            assert time.perf_counter() - start >= 4 / 8
            assert other.ping() and other.infer(obs)
        finally:
            fast.close()
            other.close()


class Gate:
    """Wraps a decoding or checking step; a call for the held request (marked "held") waits until released."""

    def __init__(self, step):
        self.step, self.entered, self.released = step, threading.Event(), threading.Event()

    def __call__(self, message, *args):
        if (b"held" if isinstance(message, bytes) else "held") in message:
            self.entered.set()
            self.released.wait(timeout=20)
        return self.step(message, *args)


@pytest.mark.parametrize("protocol", ["diyrobot-tcp", "openpi"])
def test_a_request_being_decoded_or_checked_delays_no_other_client(tiny_policy, monkeypatch, protocol):
    """While one client's request is held in its decoding, then in its checks, another client is answered, ping and
    inference, with the policy's own actions: neither the event loop nor the inference worker waits on them. Then the
    held request gets its one error reply and its connection goes on."""
    tcp = protocol == "diyrobot-tcp"
    obs = good_obs(tiny_policy)
    decode = Gate(tcp_server.decode_observation if tcp else websocket_server.unpackb)
    monkeypatch.setattr(tcp_server if tcp else websocket_server, "decode_observation" if tcp else "unpackb", decode)
    check = Gate(service_module.parse_request)
    monkeypatch.setattr(service_module, "parse_request", check)
    local = tiny_policy.infer(
        {slot: obs["images"][alias] for slot, alias in zip(tiny_policy.manifest.camera_names, obs["images"])},
        obs["prompt"],
        obs["state"],
        seed=obs["seed"],
    )
    wire = lambda o: frame({"cmd": "predict", "obs": _tcp_obs(o)}) if tcp else packb(o)
    held = obs | {"state": obs["state"][:13], "held": 1}  # refused by the checks, once they run
    with serving(tiny_policy, protocol=protocol) as port:
        holder, replies = CLIENTS[protocol](port), []
        sender = threading.Thread(target=lambda: replies.append(holder.ask_raw(wire(held))))
        sender.start()
        other = None
        try:
            answers = []
            for gate in (decode, check):
                assert gate.entered.wait(timeout=30)  # the held request is in this step now
                other = other or CLIENTS[protocol](port)
                assert other.ping()
                answers.append(other.ask_raw(wire(obs)))
                assert not gate.released.is_set() and not replies  # answered while the request was still held
                gate.released.set()
        finally:
            decode.released.set()
            check.released.set()
            sender.join(timeout=60)
        for reply in answers:
            actions = reply["actions"] if not tcp else _decoded(reply["actions"])
            np.testing.assert_allclose(actions, local.actions, atol=1e-6)
        error = replies[0]["error"] if tcp else replies[0]
        assert "state: expected shape (14,), got (13,)" in error and len(replies) == 1
        assert holder.ping() and other.ping()
        holder.close()
        other.close()


def _tcp_obs(obs: dict) -> dict:
    from kinrt_edge.serving.diyrobot_wire import encode_array

    return obs | {"images": {k: encode_array(v) for k, v in obs["images"].items()}, "state": encode_array(obs["state"])}


def _decoded(array: dict) -> np.ndarray:
    from kinrt_edge.serving.diyrobot_wire import decode_array

    return decode_array(array, "actions")


def test_the_bomb_bench_runs_split_across_cores_and_gives_the_cores_back(tiny_bundle):
    """The benchmark at tiny size: every bomb refused, every probe reply right, this process's CPUs as they were."""
    from studies.bomb_bench import run

    before = os.sched_getaffinity(0)
    report = run(tiny_bundle, ("diyrobot-tcp", "openpi"), requests=3, threads=1, split_cores=len(before) >= 2)
    assert os.sched_getaffinity(0) == before
    for protocol, figures in report["protocols"].items():
        assert figures["refused"] >= 2 and figures["not_refused"] == 0, protocol
        assert figures["idle"]["wrong_replies"] == 0 and figures["two_bombers"]["wrong_replies"] == 0, protocol
        assert figures["two_bombers"]["infer_ms"]["n"] == 3
