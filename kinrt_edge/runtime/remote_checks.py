"""What a policy server sends, checked before the robot takes it: its metadata on connect and every reply.

    fields = checked_metadata(metadata, url)            # dict of clean values for RemoteManifest, or one ConfigError
    reply = checked_reply(out, manifest, units, url)    # actions (H, D) float64 in the server's units, expert, probs, timings

A server is another machine's word: a wrong type or an absurd value (``horizon: 0``, ``image_size: 5000``,
``control_hz: 1e6``, joints in another order, a camera this robot has no name for) must stop the run before a motor
is enabled, with one error naming the field, the value sent and what was expected, never a traceback later.
The bounds are a bundle's own (kinrt_edge/core/manifest.py), except the image size, whose frames the robot
computer allocates per camera: at most 1024 pixels a side.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.joints import CAMERA_NAMES, JOINT_NAMES
from kinrt_edge.core.manifest import RTC_METHODS, UNITS
from kinrt_edge.core.text import shorten

HORIZON_RANGE = (1, 1000)
ACTION_DIM_RANGE = (1, 64)
# a bundle's lower bound; above 1024 px (3 MiB a frame, per camera) the robot computer's memory is at stake
IMAGE_SIZE_RANGE = (8, 1024)
CONTROL_HZ_RANGE = (10.0, 1000.0)  # a bundle's bounds; the robot's own rate is then required (kinrt_edge/robot/control_rate.py)
MAX_EXPERTS = 64
MAX_TIMING_MS = 1e7  # a server's own timing figure above this (almost 3 hours) is garbage, not a measurement


class _Fields:
    """Reads one message's fields; the first one that is wrong raises the run's one ConfigError."""

    def __init__(self, message: dict, url: str, what: str):
        self.message, self.url, self.what = message, url, what

    def fail(self, name: str, value: object, expected: str, shown: str | None = None):
        shown = f"{name} = {shorten(repr(value))}" if shown is None else shown
        raise ConfigError(
            f"the policy server at {self.url} sent {self.what} {shown}: expected {expected}; "
            "is it kinrt-edge serve (or openpi's server) of a bundle trained for this robot?"
        )

    def integer(self, name: str, lo: int, hi: int, default: object = None) -> int:
        value = self.message.get(name, default)
        # bool is an int to Python, never to a server: `horizon: true` is a bug on its side
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not lo <= int(value) <= hi:
            self.fail(name, value, f"a whole number in {lo}..{hi}")
        return int(value)

    def real(self, name: str, lo: float, hi: float, unit: str = "") -> float:
        value = self.message.get(name)
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) or not lo <= value <= hi:
            self.fail(name, value, f"a number in {lo:g}..{hi:g}{unit}")
        return float(value)

    def names(self, name: str) -> tuple[str, ...]:
        value = self.message.get(name)
        if not isinstance(value, (list, tuple)) or not value or not all(isinstance(v, str) and v for v in value):
            self.fail(name, value, "a non-empty list of names")
        if len(set(value)) != len(value):
            self.fail(name, value, "distinct names")
        return tuple(value)


def checked_metadata(metadata: dict, url: str, joint_names: tuple[str, ...] = JOINT_NAMES) -> dict:
    """A kinrt-edge server's metadata -> RemoteManifest's fields, each checked; ``joint_names``: the robot's order."""
    f = _Fields(metadata, url, "metadata")
    joints = f.names("joint_names")
    if joints != tuple(joint_names):
        if sorted(joints) == sorted(joint_names):
            expected = f"the robot's joints in its order {list(joint_names)} (these are the same joints in another order)"
        else:
            expected = f"the robot's joints {list(joint_names)}"
        f.fail("joint_names", list(joints), expected)
    cameras = f.names("camera_names")
    unknown = [c for c in cameras if c not in CAMERA_NAMES]
    if unknown:
        f.fail("camera_names", list(cameras), f"names of this robot's cameras {list(CAMERA_NAMES)} (unknown: {unknown})")
    horizon = f.integer("horizon", *HORIZON_RANGE)
    action_dim = f.integer("action_dim", max(ACTION_DIM_RANGE[0], len(joints)), ACTION_DIM_RANGE[1])
    if "robot_dim" in metadata:  # optional; when sent it must agree with the joints
        f.integer("robot_dim", len(joints), len(joints))
    control_hz = f.real("control_hz", *CONTROL_HZ_RANGE, unit=" Hz")
    image_size = f.integer("image_size", *IMAGE_SIZE_RANGE)
    rtc = metadata.get("rtc")
    if rtc is not None:
        if not isinstance(rtc, dict) or rtc.get("method") not in RTC_METHODS:
            f.fail("rtc", rtc, f"null or {{'method': one of {list(RTC_METHODS)}, 'max_delay': 0..horizon-1}}")
        rtc = {"method": rtc["method"], "max_delay": _Fields(rtc, url, "metadata rtc").integer("max_delay", 0, horizon - 1)}
    units = metadata.get("units")
    if units not in UNITS:
        f.fail("units", units, f"one of {list(UNITS)}")
    prompts = metadata.get("task_prompts") or None
    if prompts is not None and not (
        isinstance(prompts, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in prompts.items())
    ):
        f.fail("task_prompts", prompts, "a map of task name to prompt text")
    return dict(
        joint_names=joints,
        camera_names=cameras,
        horizon=horizon,
        action_dim=action_dim,
        control_hz=control_hz,
        image_size=image_size,
        rtc=rtc,
        task_prompts=prompts,
        units=units,
    )


def checked_reply(out: object, manifest, url: str) -> tuple[np.ndarray, int, np.ndarray, dict[str, float]]:
    """One reply -> (actions (H, robot dim) float64 as sent, expert index (-1: not said), router probs, server timings)."""
    if not isinstance(out, dict):
        raise ConfigError(f"the policy server at {url} sent a reply {shorten(repr(out))}: expected a map with 'actions'")
    f = _Fields(out, url, "a reply with")
    try:
        actions = np.asarray(out.get("actions"), dtype=np.float64)
    except (TypeError, ValueError):
        actions = np.zeros(0)
    want = (manifest.horizon, manifest.robot_dim)
    expected = f"a finite ({want[0]}, {want[1]}) chunk (horizon, robot joints)"
    if actions.shape != want:
        f.fail("actions", None, expected, shown=f"actions of shape {actions.shape}")
    if not np.isfinite(actions).all():
        f.fail("actions", None, expected, shown=f"actions with {int((~np.isfinite(actions)).sum())} values not finite")
    probs = out.get("router_probs", np.zeros(0, np.float32))
    try:
        probs = np.asarray(probs, dtype=np.float32)
    except (TypeError, ValueError):
        f.fail("router_probs", probs, f"a list of at most {MAX_EXPERTS} probabilities")
    if probs.ndim != 1 or len(probs) > MAX_EXPERTS or not np.isfinite(probs).all():
        f.fail("router_probs", probs.tolist(), f"a list of at most {MAX_EXPERTS} probabilities")
    # -1: the server does not say; else an index among its experts (router_probs, when it sends them)
    expert = f.integer("expert", -1, (len(probs) or MAX_EXPERTS) - 1, default=-1)
    timing = out.get("server_timing") or {}
    if not isinstance(timing, dict):
        f.fail("server_timing", timing, "a map of timing names to milliseconds")
    t = _Fields(timing, url, "a reply with server_timing")
    timings = {key: t.real(key, 0.0, MAX_TIMING_MS, unit=" ms") for key in ("infer_ms", "queue_ms") if key in timing}
    return actions, expert, probs, timings
