"""A real policy served on the loopback from a thread of the test process, and observations to send it."""

from __future__ import annotations

import contextlib

import numpy as np

from kinrt_edge.serving.serve import ServeOptions, make_server
from kinrt_edge.serving.server_loop import BackgroundServer


@contextlib.contextmanager
def serving(policy, **options):
    """``with serving(policy, protocol="openpi") as port:`` a server on 127.0.0.1, closed afterwards."""
    server = make_server(policy, ServeOptions(host="127.0.0.1", port=0, **options))
    try:
        with BackgroundServer(server) as running:
            yield running.port
    finally:
        server.service.close()


def observation(policy, seed: int = 0) -> tuple[dict, str, np.ndarray]:
    """Camera frames (model slot -> uint8 HWC), a prompt and a state inside the policy's statistics."""
    rng = np.random.default_rng(seed)
    size = policy.manifest.image_size
    images = {name: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for name in policy.manifest.camera_names}
    state = policy.state_stats.unnormalize(rng.uniform(-0.8, 0.8, policy.manifest.robot_dim), policy.manifest.config.norm_mode)
    return images, "press the button", np.asarray(state, np.float32)


ALIASES = {"base_0_rgb": "cam_high", "left_wrist_0_rgb": "cam_left_wrist", "right_wrist_0_rgb": "cam_right_wrist"}


def aloha_request(policy, obs_seed: int = 0, **extra) -> dict:
    """The observation as openpi's ALOHA clients (and the DIYRobot's) send it: cam_* names, uint8 CHW."""
    images, prompt, state = observation(policy, obs_seed)
    return {
        "images": {ALIASES[k]: np.ascontiguousarray(v.transpose(2, 0, 1)) for k, v in images.items()},
        "state": state,
        "prompt": prompt,
        **extra,
    }
