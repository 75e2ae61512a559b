"""`kinrt-edge serve` (openpi protocol) over real websockets on the loopback, against the real ONNX Runtime policy."""

from __future__ import annotations

import http.client

import msgpack
import numpy as np
import pytest
import websockets
from serving_helpers import ALIASES, aloha_request, observation, serving
from websockets.sync.client import connect

from kinrt_edge.core.joints import CAMERA_NAMES, GRIPPER_INDICES, JOINT_NAMES
from kinrt_edge.runtime.msgpack_numpy import packb, unpackb

GRIPPERS = list(GRIPPER_INDICES)
GRIPPER_SCALE = 50.0  # the shipped motor table's: motor rad per metre of finger travel


def client(port: int):
    ws = connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, proxy=None, open_timeout=10, legacy=True)
    return ws, unpackb(ws.recv(timeout=10))


def ask(ws, request) -> dict | str:
    ws.send(request if isinstance(request, bytes | str) else packb(request))
    reply = ws.recv(timeout=30)
    return reply if isinstance(reply, str) else unpackb(reply)


def test_the_metadata_on_connect_describes_the_policy(tiny_policy):
    m = tiny_policy.manifest
    with serving(tiny_policy, units="deg") as port:
        ws, metadata = client(port)
        ws.close()
    assert metadata["server"] == "kinrt-edge" and metadata["units"] == "deg"
    assert metadata["joint_names"] == list(JOINT_NAMES) and metadata["camera_names"] == list(CAMERA_NAMES)
    assert metadata["camera_aliases"] == {alias: slot for slot, alias in ALIASES.items()}
    assert (metadata["horizon"], metadata["action_dim"], metadata["robot_dim"]) == (m.horizon, m.action_dim, m.robot_dim)
    assert metadata["control_hz"] == m.control_hz and metadata["image_size"] == m.image_size
    assert metadata["rtc"] == m.rtc and metadata["max_delay"] == m.rtc["max_delay"] > 0


def test_actions_are_those_of_the_policy_in_process_with_openpi_server_timing(tiny_policy):
    images, prompt, state = observation(tiny_policy, seed=1)
    local = tiny_policy.infer(images, prompt, state, seed=7)
    with serving(tiny_policy) as port:
        ws, _ = client(port)
        first = ask(ws, aloha_request(tiny_policy, 1, seed=7))
        second = ask(ws, aloha_request(tiny_policy, 1, seed=7))
        ws.close()
    for reply in (first, second):
        assert reply["actions"].dtype == np.float32 and reply["actions"].shape == local.actions.shape
        np.testing.assert_allclose(reply["actions"], local.actions, atol=1e-6)
        assert reply["expert"] == local.expert and reply["masked_cameras"] == []
        np.testing.assert_allclose(reply["router_probs"], local.router_probs, atol=1e-6)
        assert set(reply["policy_timing"]) >= {"prefix", "denoise", "total"}
    assert set(first["server_timing"]) == {"infer_ms", "queue_ms"}  # openpi: prev_total_ms only from the second on
    assert set(second["server_timing"]) == {"infer_ms", "queue_ms", "prev_total_ms"} and second["server_timing"]["prev_total_ms"] > 0


def test_camera_names_layouts_and_a_missing_camera(tiny_policy):
    images, prompt, state = observation(tiny_policy, seed=2)
    with serving(tiny_policy) as port:
        ws, _ = client(port)
        hwc_slots = ask(ws, {"images": images, "state": state, "prompt": prompt, "seed": 1})
        chw_aliases = ask(ws, aloha_request(tiny_policy, 2, seed=1))
        extra = aloha_request(tiny_policy, 2, seed=1)
        extra["images"]["cam_low"] = extra["images"]["cam_high"]  # ALOHA's fourth camera: not this policy's
        with_low = ask(ws, extra)
        partial = {k: v for k, v in images.items() if k != "left_wrist_0_rgb"}
        masked = ask(ws, {"images": partial, "state": state, "prompt": prompt, "seed": 1})
        ws.close()
    np.testing.assert_array_equal(hwc_slots["actions"], chw_aliases["actions"])
    np.testing.assert_array_equal(hwc_slots["actions"], with_low["actions"])
    local = tiny_policy.infer(partial, prompt, state, seed=1)  # the policy masks the view it was not given
    assert masked["masked_cameras"] == ["left_wrist_0_rgb"]
    np.testing.assert_allclose(masked["actions"], local.actions, atol=1e-6)
    assert np.abs(masked["actions"] - hwc_slots["actions"]).max() > 1e-6


def test_committed_actions_start_the_remote_chunk(tiny_policy):
    request = aloha_request(tiny_policy, 3, seed=2)
    with serving(tiny_policy) as port:
        ws, _ = client(port)
        plain = ask(ws, request)
        committed = plain["actions"][:4] + np.float32(0.02)
        out = ask(ws, request | {"committed": committed})
        ws.close()
    np.testing.assert_allclose(out["actions"][:4], committed, atol=2e-5)
    assert np.abs(out["actions"][4:] - plain["actions"][4:]).max() > 1e-5


def test_units_deg_takes_the_state_and_gives_the_actions_in_degrees_grippers_as_motor_angle(tiny_policy):
    request = aloha_request(tiny_policy, 4, seed=5)
    with serving(tiny_policy, units="rad") as port:
        ws, _ = client(port)
        rad = ask(ws, request)
        ws.close()
    state = request["state"].astype(np.float64)
    deg_state = np.rad2deg(state)
    deg_state[GRIPPERS] = np.rad2deg(GRIPPER_SCALE * state[GRIPPERS])  # the gripper's motor angle, not its metres in "degrees"
    with serving(tiny_policy, units="deg") as port:
        ws, _ = client(port)
        deg = ask(ws, request | {"state": deg_state.astype(np.float32)})
        ws.close()
    want = np.rad2deg(rad["actions"].astype(np.float64))
    want[:, GRIPPERS] = np.rad2deg(GRIPPER_SCALE * rad["actions"][:, GRIPPERS])
    np.testing.assert_allclose(deg["actions"], want, rtol=1e-5, atol=1e-3)


def test_the_health_check_answers_ok_over_plain_http(tiny_policy):
    with serving(tiny_policy) as port:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        conn.request("GET", "/healthz")
        response = conn.getresponse()
        assert (response.status, response.read()) == (200, b"OK\n")
        conn.close()


def _bad_requests(policy) -> list[tuple[object, str]]:
    good = aloha_request(policy)
    without = lambda key: {k: v for k, v in good.items() if k != key}
    cam = lambda image: good | {"images": good["images"] | {"cam_high": image}}
    ndarray = lambda data, dtype, shape: {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}
    return [
        (b"\x93\x01", "not a msgpack message"),
        (b"\xff" * 100, "not a msgpack message"),
        ("a text frame", "binary msgpack frame"),
        (packb([1, 2, 3]), "a request is a map"),
        (packb(without("state")), "missing keys ['state']"),
        (packb(without("images")), "missing keys ['images']"),
        (packb(without("prompt")), "missing keys ['prompt']"),
        (packb(good | {"state": np.zeros(13, np.float32)}), "state: expected shape (14,), got (13,)"),
        (packb(good | {"state": np.zeros((14, 1), np.float32)}), "state: expected shape (14,), got (14, 1)"),
        (packb(good | {"state": np.zeros(14, np.int32)}), "state: expected a float array of shape (14,), got int32"),
        (packb(good | {"state": np.full(14, np.nan, np.float32)}), "state: holds NaN"),
        (packb(good | {"state": ["a"] * 14}), "state: expected numbers"),
        (packb(good | {"state": np.zeros(2_000_000, np.float32)}), "state: expected shape (14,), got (2000000,)"),  # 8 MB
        (packb(good | {"prompt": 3}), "prompt: expected the instruction as non-empty text, got int"),
        (packb(good | {"prompt": "   "}), "prompt: expected the instruction as non-empty text"),
        (packb(good | {"prompt": "word " * 400}), "prompt"),  # longer than the policy's tokens
        (packb(good | {"images": "cam_high"}), "images: expected a map"),
        (packb(good | {"images": {"cam_lefty": good["images"]["cam_high"]}}), "images: none of the policy's cameras"),
        (packb(cam(np.zeros((3, 64, 64), np.float32))), "images.cam_high: expected a uint8 RGB image"),
        (packb(cam(np.zeros((64, 64), np.uint8))), "images.cam_high: expected a uint8 RGB image"),
        (packb(cam(np.zeros((4, 64, 64), np.uint8))), "images.cam_high: expected a uint8 RGB image"),
        (packb(cam(np.zeros((3, 5000, 2), np.uint8))), "images.cam_high: an image of 5000x2 pixels"),
        (packb(good | {"images": good["images"] | {"base_0_rgb": good["images"]["cam_high"]}}), "given twice"),
        (packb(good | {"committed": np.zeros((3, 13), np.float32)}), "committed: expected shape (d, 14), got (3, 13)"),
        (packb(good | {"committed": np.zeros((policy.max_delay + 1, 14), np.float32)}), "committed: "),
        (packb(good | {"seed": -1}), "seed: expected a non-negative integer"),
        (packb(good | {"seed": "x"}), "seed: expected a non-negative integer"),
        (msgpack.packb({"images": {}, "state": ndarray(b"\0" * 10, "<f4", [14]), "prompt": "x"}), "needs 56 bytes, got 10"),
        (msgpack.packb({"images": {}, "state": ndarray(b"\0" * 8, "|O", [1]), "prompt": "x"}), "not allowed"),
    ]


def test_bad_requests_each_get_an_error_and_the_connection_goes_on(tiny_policy):
    bad = _bad_requests(tiny_policy)
    with serving(tiny_policy, read_bytes_per_s=float(1 << 40)) as port:  # the checks, not the byte rate
        ws, _ = client(port)
        for request, match in bad:
            reply = ask(ws, request)
            assert isinstance(reply, str) and reply.startswith("error: ") and match in reply, (match, reply)
            assert "Traceback" not in reply
        good = ask(ws, aloha_request(tiny_policy))  # the same connection, after every bad request
        ws.close()
    assert good["actions"].shape == (tiny_policy.manifest.horizon, 14)


def test_a_message_over_the_limit_closes_only_its_connection(tiny_policy):
    with serving(tiny_policy, max_message_bytes=1 << 20) as port:
        ws, _ = client(port)
        ws.send(packb(aloha_request(tiny_policy) | {"padding": np.zeros(2 << 20, np.uint8)}))
        with pytest.raises(websockets.ConnectionClosed) as closed:
            ws.recv(timeout=30)
        assert closed.value.rcvd.code == 1009  # message too big
        ws2, metadata = client(port)  # the server goes on
        assert metadata["server"] == "kinrt-edge"
        assert not isinstance(ask(ws2, aloha_request(tiny_policy)), str)
        ws2.close()


def test_units_deg_maps_the_gripper_through_the_motors_table_given(tiny_policy, tmp_path):
    """`serve --units deg --motors T.toml`: a gripper's motor angle follows that table's scale, not the shipped one's."""
    from importlib import resources

    shipped = resources.files("firmware_bridge").joinpath("motors.toml").read_text()
    assert shipped.count("scale = 50.0") == 2
    (tmp_path / "t.toml").write_text(shipped.replace("scale = 50.0", "scale = 40.0", 1))  # the left gripper's
    request = aloha_request(tiny_policy, 4, seed=5)
    with serving(tiny_policy, units="rad") as port:
        ws, _ = client(port)
        rad = ask(ws, request)
        ws.close()
    state = np.rad2deg(request["state"].astype(np.float64))
    state[GRIPPERS] = np.rad2deg([40.0, 50.0] * request["state"][GRIPPERS].astype(np.float64))
    with serving(tiny_policy, units="deg", motors=tmp_path / "t.toml") as port:
        ws, _ = client(port)
        deg = ask(ws, request | {"state": state.astype(np.float32)})
        ws.close()
    np.testing.assert_allclose(deg["actions"][:, GRIPPERS], np.rad2deg([40.0, 50.0] * rad["actions"][:, GRIPPERS]), rtol=1e-5, atol=1e-3)
