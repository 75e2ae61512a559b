"""Hypothesis over both server protocols' messages: whatever a client sends, a served policy answers each
message once, in its protocol, with its actions or with one error that says what is wrong (never an internal error, a
traceback or a closed connection), and a well-behaved client on another connection is answered all along."""

from __future__ import annotations

import base64
import json
import struct
import threading

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from serving_helpers import serving

from kinrt_edge.runtime.msgpack_numpy import packb
from kinrt_edge.serving.diyrobot_wire import HEADER, encode_array
from studies.bomb_bench import CLIENTS, good_obs, jpeg_bomb, png_bomb

# The well-behaved client's websocket pings draw their payloads from `random` in its own thread, while hypothesis draws.
pytestmark = pytest.mark.filterwarnings("ignore:Do not use the `random` module inside strategies")
MAX_BYTES = 1 << 20  # the servers under test refuse frames over 1 MiB, so oversized frames are cheap to send
FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def nested(integers):
    leaf = st.none() | st.booleans() | integers | st.floats(allow_nan=False) | st.text(max_size=20)
    return st.recursive(
        leaf, lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5), max_leaves=30
    )


json_value = nested(st.integers(-(2**70), 2**70))
msgpack_value = nested(st.integers(-(2**63), 2**64 - 1))  # msgpack has no wider integers
sizes = st.lists(st.integers(-3, 2**40) | st.sampled_from([0, 1, 3, 14, 32]), max_size=9)
dtypes = st.sampled_from(["float32", "float64", "uint8", "int64", "bool", "object", "<U3", "complex64", "V4", "", "x"]) | st.text(
    max_size=6
)


@st.composite
def wire_array(draw) -> dict:
    """The TCP protocol's tagged array, its fields each possibly wrong."""
    data = draw(st.binary(max_size=256))
    return {
        "__numpy_array__": draw(st.sampled_from([True, 1, "yes"])),
        "data": draw(st.sampled_from([base64.b64encode(data).decode(), "not base64!", data.hex()])),
        "dtype": draw(dtypes),
        "shape": draw(sizes | json_value),
    }


@st.composite
def image_file(draw) -> str:
    """base64 of an image file: a real small PNG, a header that declares another size, or arbitrary bytes."""
    width, height = draw(st.integers(1, 5000)), draw(st.integers(1, 5000))
    raw = draw(st.sampled_from([png_bomb(width, height, 50), jpeg_bomb(width, height)]) | st.binary(max_size=64))
    return base64.b64encode(raw[: draw(st.integers(0, len(raw)))]).decode()


def tcp_obs(good: dict):
    """A good observation with any of its fields replaced, dropped or added."""
    camera = next(iter(good["images"]))
    field = st.one_of(json_value, wire_array(), image_file())
    images = st.dictionaries(st.sampled_from([camera, "cam_x", ""]) | st.text(max_size=5), field, max_size=4) | json_value
    return (
        st.fixed_dictionaries(
            {},
            optional={
                "images": st.just(good["images"]) | images,
                "state": st.just(good["state"]) | field,
                "prompt": st.text(max_size=80) | json_value,
            },
        ).map(lambda o: good | o)
        | st.dictionaries(st.text(max_size=8), field, max_size=4)
        | json_value
    )


def tcp_message(good: dict):
    """A whole framed message: a command (known or not) with a fuzzed observation, any JSON, or any bytes."""
    command = st.fixed_dictionaries(
        {"cmd": st.sampled_from(["predict", "ping", "metadata", "auth"]) | json_value}, optional={"obs": tcp_obs(good)}
    )
    body = command.map(lambda m: json.dumps(m).encode()) | json_value.map(lambda v: json.dumps(v).encode()) | st.binary(max_size=300)
    oversized = st.integers(MAX_BYTES + 1, MAX_BYTES + 4096).map(lambda n: HEADER.pack(n) + b"{" * n)
    return body.map(lambda b: HEADER.pack(len(b)) + b) | oversized


def openpi_obs(good: dict):
    """msgpack maps with numpy arrays of any dtype and shape in any field, and the good fields mixed in."""
    array = st.builds(
        lambda dtype, shape, seed: np.random.default_rng(seed).integers(0, 255, shape).astype(dtype),
        st.sampled_from([np.uint8, np.float32, np.int64, np.bool_, np.float16]),
        st.lists(st.integers(0, 6), max_size=4),
        st.integers(0, 99),
    )
    raw_array = st.fixed_dictionaries(
        {b"__ndarray__": st.just(True), b"data": st.binary(max_size=64), b"dtype": dtypes, b"shape": sizes | msgpack_value}
    )
    field = st.one_of(msgpack_value, array, raw_array, st.binary(max_size=32))
    images = st.dictionaries(st.sampled_from(list(good["images"]) + ["cam_x"]), field, max_size=4) | field
    return st.fixed_dictionaries(
        {},
        optional={
            "images": st.just(good["images"]) | images,
            "state": st.just(good["state"]) | field,
            "prompt": st.text(max_size=80) | field,
        },
    ).map(lambda o: good | o) | st.dictionaries(st.text(max_size=8), field, max_size=4)


def openpi_message(good: dict):
    return openpi_obs(good).map(packb) | st.binary(max_size=300) | st.text(max_size=50)


def _well_behaved(protocol: str, port: int, obs: dict, stop: threading.Event, answers: list, failures: list) -> None:
    """Another client pinging and inferring on its own connection for as long as the fuzzing runs."""
    client = CLIENTS[protocol](port)
    try:
        while not stop.is_set():
            answers.append(client.ping() and client.infer(obs))
    except Exception as err:  # recorded: the test fails on it
        failures.append(repr(err))
    finally:
        client.close()


def _fuzzed(protocol: str, policy, message_strategy, answered_as_expected) -> None:
    obs = good_obs(policy)
    good = (
        obs if protocol == "openpi" else {"images": {k: encode_array(v) for k, v in obs["images"].items()}, "state": obs["state"].tolist()}
    )
    good = good | {"prompt": obs["prompt"]}
    with serving(policy, protocol=protocol, max_message_bytes=MAX_BYTES) as port:
        stop, answers, failures = threading.Event(), [], []
        other = threading.Thread(target=_well_behaved, args=(protocol, port, obs, stop, answers, failures))
        other.start()
        fuzzer = CLIENTS[protocol](port)

        @FUZZ
        @given(message=message_strategy(good))
        def one(message):
            reply = fuzzer.ask_raw(message) if protocol == "diyrobot-tcp" or not isinstance(message, str) else _ask_text(fuzzer, message)
            answered_as_expected(reply)
            assert fuzzer.ping()  # the same connection goes on

        try:
            one()
            assert fuzzer.infer(obs)
        finally:
            stop.set()
            other.join(timeout=120)
            fuzzer.close()
        assert not failures and answers and all(answers), failures  # the other client: every answer, never an error


def _ask_text(client, text: str):
    client.ws.send(text)
    return client.ws.recv(timeout=120)


def _one_error(error: str) -> None:
    assert isinstance(error, str) and error and len(error) < 2000
    assert "Traceback" not in error and "internal error" not in error, error


def test_tcp_any_message_gets_one_reply_and_the_connection_goes_on(tiny_policy):
    def expected(reply):
        assert isinstance(reply, dict) and reply.get("ok") in (True, False), reply
        if reply["ok"] is False:
            _one_error(reply["error"])
        elif "actions" in reply:
            assert reply["actions"]["shape"] == [tiny_policy.manifest.horizon, tiny_policy.manifest.robot_dim]

    _fuzzed("diyrobot-tcp", tiny_policy, tcp_message, expected)


def test_openpi_any_message_gets_one_reply_and_the_connection_goes_on(tiny_policy):
    def expected(reply):
        if isinstance(reply, str):
            assert reply.startswith("error: ")
            _one_error(reply)
        else:
            assert isinstance(reply, dict) and reply["actions"].shape == (tiny_policy.manifest.horizon, tiny_policy.manifest.robot_dim)

    _fuzzed("openpi", tiny_policy, openpi_message, expected)


@pytest.mark.parametrize("protocol", ["diyrobot-tcp", "openpi"])
def test_an_oversized_frame_is_answered_in_its_protocol_and_the_server_goes_on(tiny_policy, protocol):
    """TCP: one error reply, the body dropped, the same connection goes on. openpi: the websocket layer's own reply to
    a message over the limit (close code 1009); the server goes on for a new connection."""
    obs = good_obs(tiny_policy)
    with serving(tiny_policy, protocol=protocol, max_message_bytes=MAX_BYTES) as port:
        client = CLIENTS[protocol](port)
        if protocol == "diyrobot-tcp":
            reply = client.ask_raw(struct.pack(">I", MAX_BYTES + 1) + b" " * (MAX_BYTES + 1))
            assert reply["ok"] is False and f"limit of {MAX_BYTES}" in reply["error"]
            assert client.ping() and client.infer(obs)
        else:
            from websockets.exceptions import ConnectionClosedError

            client.ws.send(b"\0" * (MAX_BYTES + 1))
            with pytest.raises(ConnectionClosedError) as closed:
                client.ws.recv(timeout=60)
            assert closed.value.rcvd.code == 1009
        client.close()
        again = CLIENTS[protocol](port)
        assert again.ping() and again.infer(obs)
        again.close()
