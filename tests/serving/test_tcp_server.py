"""`kinrt-edge serve --protocol diyrobot-tcp`: 4-byte big-endian length + JSON, JPEG or array images, over the loopback."""

from __future__ import annotations

import base64
import json
import socket
import struct

import cv2
import numpy as np
from serving_helpers import ALIASES, observation, serving

from firmware_bridge.motor_table import MotorTable
from kinrt_edge.core.joints import GRIPPER_INDICES, JOINT_NAMES
from kinrt_edge.core.units import UnitConversion
from kinrt_edge.serving.diyrobot_wire import encode_array, frame


class TcpClient:
    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=30)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendall(data)

    def read(self) -> dict | None:
        header = self._exactly(4)
        if header is None:
            return None
        return json.loads(self._exactly(struct.unpack(">I", header)[0]))

    def ask(self, message: dict) -> dict:
        self.send_raw(frame(message))
        return self.read()

    def _exactly(self, n: int) -> bytes | None:
        data = b""
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            if not chunk:
                return None
            data += chunk
        return data

    def close(self) -> None:
        self.sock.close()


def decoded(array: dict) -> np.ndarray:
    return np.frombuffer(base64.b64decode(array["data"]), dtype=array["dtype"]).reshape(array["shape"])


def jpeg(image_rgb: np.ndarray) -> str:
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return base64.b64encode(data.tobytes()).decode()


def test_predict_with_array_images_gives_the_policys_actions(tiny_policy):
    images, prompt, state = observation(tiny_policy, 1)
    local = tiny_policy.infer(images, prompt, state, seed=3)
    obs = {
        "images": {ALIASES[k]: encode_array(v.transpose(2, 0, 1)) for k, v in images.items()},
        "images_prev": {},  # the DIYRobot's client also sends the previous frames: ignored
        "state": encode_array(state),
        "prompt": prompt,
        "seed": 3,
    }
    with serving(tiny_policy, protocol="diyrobot-tcp") as port:
        client = TcpClient(port)
        assert client.ask({"cmd": "ping"}) == {"ok": True}
        metadata = client.ask({"cmd": "metadata"})
        first = client.ask({"cmd": "predict", "obs": obs})
        second = client.ask({"cmd": "predict", "obs": obs | {"state": state.tolist()}})  # a plain JSON list works too
        client.close()
    assert metadata["ok"] and metadata["metadata"]["server"] == "kinrt-edge" and metadata["metadata"]["units"] == "rad"
    for reply in (first, second):
        assert reply["ok"] is True and reply["expert"] == local.expert
        np.testing.assert_allclose(decoded(reply["actions"]), local.actions, atol=1e-6)
    assert "prev_total_ms" not in first["server_timing"] and second["server_timing"]["prev_total_ms"] > 0


def test_jpeg_images_and_degrees_as_the_diyrobot_sends_them(tiny_policy):
    images, prompt, state = observation(tiny_policy, 2)
    # what the server decodes is what OpenCV decodes from the same JPEG: the in-process reference gets those pixels
    seen = {
        k: cv2.cvtColor(cv2.imdecode(np.frombuffer(base64.b64decode(jpeg(v)), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        for k, v in images.items()
    }
    local = tiny_policy.infer(seen, prompt, state, seed=4)
    # the DIYRobot's units: arm joints in degrees, each gripper as its motor angle (the shipped table: 50 motor rad per metre)
    wire = UnitConversion.for_table("deg", JOINT_NAMES, MotorTable.default())
    assert wire.factor[GRIPPER_INDICES[0]] == np.rad2deg(50.0)
    obs = {"images": {ALIASES[k]: jpeg(v) for k, v in images.items()}, "state": wire.to_bundle(state).tolist(), "prompt": prompt, "seed": 4}
    with serving(tiny_policy, protocol="diyrobot-tcp", units="deg") as port:
        client = TcpClient(port)
        reply = client.ask({"cmd": "predict", "obs": obs})
        client.close()
    assert reply["ok"], reply
    np.testing.assert_allclose(decoded(reply["actions"]), wire.to_bundle(local.actions), rtol=1e-4, atol=1e-2)


def test_bad_messages_each_get_an_error_reply_and_the_server_goes_on(tiny_policy):
    images, prompt, state = observation(tiny_policy, 0)
    good = {"images": {"cam_high": jpeg(images["base_0_rgb"])}, "state": state.tolist(), "prompt": prompt}
    body = lambda raw: struct.pack(">I", len(raw)) + raw
    bad = [
        (body(b"{not json"), "not UTF-8 JSON"),
        (body(b"\xff\xfe"), "not UTF-8 JSON"),
        (body(b"[1, 2]"), '"cmd"'),
        (frame({"cmd": "fly"}), "unknown cmd 'fly'"),
        (frame({"cmd": "predict"}), '"predict" needs "obs"'),
        (frame({"cmd": "predict", "obs": [1]}), "obs: expected a map"),
        (frame({"cmd": "predict", "obs": good | {"state": [0.0] * 13}}), "state: expected shape (14,), got (13,)"),
        (frame({"cmd": "predict", "obs": good | {"state": [True] * 14}}), "state: expected numbers"),
        (frame({"cmd": "predict", "obs": good | {"images": {"cam_high": "not base64!"}}}), "images.cam_high: expected a base64 JPEG"),
        (frame({"cmd": "predict", "obs": good | {"images": {"cam_high": base64.b64encode(b"GIF89a").decode()}}}), "not a JPEG or PNG"),
        (frame({"cmd": "predict", "obs": good | {"images": {"cam_high": [[1, 2, 3]]}}}), "images.cam_high: expected a uint8 RGB image"),
        (
            frame(
                {"cmd": "predict", "obs": good | {"state": {"__numpy_array__": True, "data": "AAAA", "dtype": "float32", "shape": [14]}}}
            ),
            "needs 56 bytes, got 3",
        ),
        (
            frame({"cmd": "predict", "obs": good | {"state": {"__numpy_array__": True, "data": "", "dtype": "object", "shape": [0]}}}),
            "numeric dtype",
        ),
        (frame({"cmd": "predict", "obs": good | {"state": encode_array(np.zeros(2_000_000, np.float32))}}), "got (2000000,)"),
    ]
    with serving(tiny_policy, protocol="diyrobot-tcp", max_message_bytes=16 << 20, read_bytes_per_s=float(1 << 40)) as port:
        client = TcpClient(port)
        for raw, match in bad:
            client.send_raw(raw)
            reply = client.read()
            assert reply["ok"] is False and match in reply["error"], (match, reply)
        assert client.ask({"cmd": "predict", "obs": good})["ok"] is True  # the same connection, after every bad message
        oversized = (16 << 20) + 1
        client.send_raw(struct.pack(">I", oversized))  # a frame header over the limit: refused before its body is read
        reply = client.read()
        assert reply["ok"] is False and "over this server's limit" in reply["error"] and "goes on" in reply["error"]
        client.send_raw(b"\x5b" * oversized)  # the body arrives later: dropped piece by piece, the stream stays in step
        assert client.ask({"cmd": "ping"}) == {"ok": True}
        assert client.ask({"cmd": "predict", "obs": good})["ok"] is True
        client.send_raw(struct.pack(">I", 1 << 30) + b"[" * 1000)  # announces 1 GiB, sends 1000 bytes and hangs up
        assert client.read()["ok"] is False
        client.close()
        again = TcpClient(port)  # the server goes on
        assert again.ask({"cmd": "ping"}) == {"ok": True}
        again.close()
