"""The robot's side of the link (kinrt_edge/runtime/remote_policy.py) against a real server: the executor's PolicyLike,
a server without metadata (plain openpi), an answer too late, a server that goes away."""

from __future__ import annotations

import time

import numpy as np
import pytest
from serving_helpers import observation, serving

from kinrt_edge.core.errors import RemotePolicyError
from kinrt_edge.runtime.remote_policy import RemotePolicy


def test_remote_inference_is_the_local_one_with_the_round_trip_timed(tiny_policy):
    images, prompt, state = observation(tiny_policy, 5)
    local = tiny_policy.infer(images, prompt, state, seed=9, committed=state[None].repeat(3, 0))
    with serving(tiny_policy, units="deg") as port:  # degrees on the wire: converted at both ends
        remote = RemotePolicy(f"ws://127.0.0.1:{port}")
        out = remote.infer(images, prompt, state, seed=9, committed=state[None].repeat(3, 0))
        remote.close()
    assert remote.units == "deg" and remote.max_delay == tiny_policy.max_delay > 0
    assert remote.manifest.joint_names == tiny_policy.manifest.joint_names and remote.manifest.horizon == tiny_policy.manifest.horizon
    np.testing.assert_allclose(out.actions, local.actions, atol=1e-5)
    assert out.expert == local.expert and out.timings_ms["round_trip"] >= out.timings_ms["server_infer"] > 0
    assert out.timings_ms["total"] == out.timings_ms["round_trip"]


def test_a_server_without_metadata_needs_the_bundle(tiny_policy, tiny_bundle):
    from kinrt_edge.core.manifest import read_manifest
    from kinrt_edge.serving.serve import ServeOptions, make_server
    from kinrt_edge.serving.server_loop import BackgroundServer

    server = make_server(tiny_policy, ServeOptions(host="127.0.0.1", port=0))
    server.service.metadata = {}
    try:
        with BackgroundServer(server) as running:
            url = f"ws://127.0.0.1:{running.port}"
            with pytest.raises(RemotePolicyError, match="sent no kinrt-edge metadata.*give --bundle"):
                RemotePolicy(url)
            remote = RemotePolicy(url, bundle_manifest=read_manifest(tiny_bundle))
            images, prompt, state = observation(tiny_policy, 0)
            out = remote.infer(images, prompt, state, seed=1, committed=state[None])
            remote.close()
    finally:
        server.service.close()
    assert remote.max_delay == 0 and remote.manifest.rtc is None  # nothing committed to a server that may not take it
    assert out.actions.shape == (tiny_policy.manifest.horizon, 14) and out.expert == tiny_policy.infer(images, prompt, state, seed=1).expert


class Slow:
    def __init__(self, policy, seconds):
        self.policy, self.manifest, self.seconds = policy, policy.manifest, seconds

    def infer(self, *args, **kwargs):
        time.sleep(self.seconds)
        return self.policy.infer(*args, **kwargs)


def test_an_answer_later_than_the_timeout_makes_the_policy_fail(tiny_policy):
    images, prompt, state = observation(tiny_policy, 0)
    with serving(Slow(tiny_policy, 1.5)) as port:
        remote = RemotePolicy(f"ws://127.0.0.1:{port}", timeout_s=0.3)
        with pytest.raises(RemotePolicyError, match=r"no answer within 0.3 s"):
            remote.infer(images, prompt, state)
        assert isinstance(remote.failure(), RemotePolicyError)  # unusable from now on: a late reply must not be taken
        with pytest.raises(RemotePolicyError, match="no answer within"):
            remote.infer(images, prompt, state)


def test_a_server_that_goes_away_is_reported_by_failure(tiny_policy):
    with serving(tiny_policy) as port:
        remote = RemotePolicy(f"ws://127.0.0.1:{port}")
        assert remote.failure() is None
    deadline = time.monotonic() + 10
    while remote.failure() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert "the connection was closed" in str(remote.failure())
    with pytest.raises(RemotePolicyError, match="connection was closed"):
        remote.infer(*observation(tiny_policy, 0))


def test_nothing_listening_is_a_clear_error():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # free, and nobody listens once closed
    with pytest.raises(RemotePolicyError, match=f"cannot connect to the policy server at ws://127.0.0.1:{port}"):
        RemotePolicy(f"ws://127.0.0.1:{port}", timeout_s=2)
    with pytest.raises(Exception, match="give the server as ws://HOST:PORT"):
        RemotePolicy("http://127.0.0.1:1")
