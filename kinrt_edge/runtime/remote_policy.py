"""A policy on a server (``kinrt-edge serve``, or openpi's own websocket server) as the chunk executor's PolicyLike.

    policy = RemotePolicy("ws://gpu-box:8000", timeout_s=2.0)
    out = policy.infer(images, prompt, state)        # .actions (H, 14) absolute targets, .timings_ms["round_trip"]

Only inference runs remotely: the executor, the safety layer and the bridge stay on the robot computer, and the
executor measures the round trip as it measures local inference, so the delay it plans for includes the link.
The manifest comes from the server's metadata; a plain openpi server sends none, so then the bundle it serves must be
given (its horizon, control rate, image size, cameras). Images go as openpi's ALOHA clients send them (the DIYRobot's
camera names, uint8 CHW). A link that drops or an answer later than ``timeout_s`` makes the policy unusable:
``infer`` raises ``RemotePolicyError`` and so does ``failure()``, which the executor checks every tick, so the robot
is stopped and parked rather than run on. Every field the server sends, in its metadata and in each reply, is checked
(``remote_checks``) before it is used: a wrong one is one ConfigError, before the robot opens when the server sends it
on connect or in its first reply, and it stops the robot like a dropped link when it comes later.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import websockets
from websockets.protocol import State
from websockets.sync.client import connect

from firmware_bridge.motor_table import MotorTable
from kinrt_edge.core.api_key import API_KEY_ENV, authorization_header, check_api_key
from kinrt_edge.core.errors import ConfigError, KinRTError, ObservationError, RemotePolicyError
from kinrt_edge.core.joints import CAMERA_ALIASES
from kinrt_edge.core.units import UnitConversion
from kinrt_edge.runtime.msgpack_numpy import packb, unpackb
from kinrt_edge.runtime.remote_checks import checked_metadata, checked_reply

SLOT_TO_ALIAS = {slot: alias for alias, slot in CAMERA_ALIASES.items()}
MAX_REPLY_BYTES = 64 << 20
METADATA_KEYS = ("joint_names", "camera_names", "horizon", "action_dim", "control_hz", "image_size", "units")


@dataclass(frozen=True)
class RemoteManifest:
    """The part of a bundle's manifest the executor and the robot loop read."""

    joint_names: tuple[str, ...]
    camera_names: tuple[str, ...]
    horizon: int
    action_dim: int
    control_hz: float
    image_size: int
    rtc: dict | None = None
    task_prompts: dict[str, str] | None = None

    @property
    def robot_dim(self) -> int:
        return len(self.joint_names)

    @classmethod
    def from_metadata(cls, metadata: dict, url: str) -> RemoteManifest:
        missing = [k for k in METADATA_KEYS if k not in metadata]
        if missing:
            raise ConfigError(
                f"the policy server at {url} sent metadata without {missing}: expected each of {list(METADATA_KEYS)}; "
                "is it kinrt-edge serve of this version?"
            )
        fields = checked_metadata(metadata, url)
        del fields["units"]  # the wire's, not the policy's
        return cls(**fields)

    @classmethod
    def from_bundle(cls, manifest) -> RemoteManifest:
        return cls(
            tuple(manifest.joint_names),
            tuple(manifest.camera_names),
            int(manifest.horizon),
            int(manifest.action_dim),
            float(manifest.control_hz),
            int(manifest.image_size),
            None,  # an openpi server takes no committed actions
            manifest.task_prompts,
        )


@dataclass
class RemoteOutput:
    actions: np.ndarray  # (H, robot dim) absolute targets, rad
    expert: int  # -1: the server does not say
    router_probs: np.ndarray
    timings_ms: dict[str, float] = field(default_factory=dict)


class RemotePolicy:
    def __init__(self, url: str, timeout_s: float = 2.0, bundle_manifest=None, table: MotorTable | None = None, api_key: str | None = None):
        """``api_key``: sent as openpi-client sends it (kinrt_edge/core/api_key.py); None: no Authorization header."""
        if not url.startswith(("ws://", "wss://")):
            raise KinRTError(f"--policy {url}: give the server as ws://HOST:PORT (kinrt-edge serve, or an openpi policy server)")
        self.url, self.timeout_s = url, float(timeout_s)
        api_key = check_api_key(api_key)
        self._error: KinRTError | None = None
        try:
            # keepalive pings notice a link that died without closing (a pulled cable) within a ping period + timeout
            self._ws = connect(
                url,
                compression=None,
                max_size=MAX_REPLY_BYTES,
                open_timeout=self.timeout_s,
                proxy=None,
                ping_interval=1.0,
                ping_timeout=self.timeout_s,
                close_timeout=1.0,  # closing a dead link must not stall the control loop
                legacy=True,  # a connection held for the whole run, not a `with` block
                additional_headers=None if api_key is None else authorization_header(api_key),
            )
            metadata = unpackb(self._ws.recv(timeout=self.timeout_s))
        except websockets.InvalidStatus as err:
            if err.response.status_code != 401:
                raise RemotePolicyError(f"the policy server at {url} refused the connection (HTTP {err.response.status_code})") from None
            sent = "refused the API key it was sent" if api_key is not None else "needs an API key"
            raise RemotePolicyError(
                f"the policy server at {url} {sent} (HTTP 401): give the key it serves with as --api-key KEY (or ${API_KEY_ENV})"
            ) from None
        except (
            OSError,
            TimeoutError,
            websockets.InvalidHandshake,
            websockets.InvalidURI,
            websockets.ConnectionClosed,
            ObservationError,
        ) as err:
            raise RemotePolicyError(
                f"cannot connect to the policy server at {url} ({type(err).__name__}: {err}); is kinrt-edge serve running there?"
            ) from None
        self.metadata = metadata if isinstance(metadata, dict) else {}
        self.ours = self.metadata.get("server") == "kinrt-edge"  # else a plain openpi server: no seeds, no committed actions
        if self.ours:
            try:
                self.manifest = RemoteManifest.from_metadata(self.metadata, url)
            except KinRTError:
                self.close()
                raise
            self.units = str(self.metadata["units"])
        elif bundle_manifest is not None:
            self.manifest, self.units = RemoteManifest.from_bundle(bundle_manifest), "rad"
        else:
            self.close()
            raise RemotePolicyError(
                f"the policy server at {url} sent no kinrt-edge metadata (a plain openpi server sends {self.metadata!r}): "
                "give --bundle with the bundle it serves (for its horizon, control rate, image size and cameras)"
            )
        self.max_delay = int((self.manifest.rtc or {}).get("max_delay", 0)) if self.ours else 0
        # the wire's units <-> the robot's, a gripper through the robot's table (default: the shipped one), as `serve` does
        self.wire = UnitConversion.for_table(self.units, self.manifest.joint_names, table or MotorTable.default())

    def _fail(self, message: str) -> RemotePolicyError:
        self._error = RemotePolicyError(f"policy server {self.url}: {message}; the robot was stopped")
        self._ws.close()
        return self._error

    def failure(self) -> KinRTError | None:
        """The error that makes this policy unusable (link dropped, timed out), or None; cheap, checked every tick."""
        if self._error is None and self._ws.state in (State.CLOSING, State.CLOSED):
            why = f"code {self._ws.close_code}" + (f", {self._ws.close_reason}" if self._ws.close_reason else "")
            self._fail(f"the connection was closed ({why})")
        return self._error

    def _observation(self, images, prompt, state, seed, committed) -> dict:
        convert = self.wire.to_bundle
        obs = {
            # openpi's ALOHA-style keys: the DIYRobot's camera names, channels first
            "images": {
                SLOT_TO_ALIAS.get(name, name): np.ascontiguousarray(np.moveaxis(np.asarray(img, np.uint8), -1, 0))
                for name, img in images.items()
            },
            "state": convert(state),
            "prompt": prompt,
        }
        if self.ours:
            if seed is not None:
                obs["seed"] = int(seed)
            if committed is not None and len(committed):
                obs["committed"] = convert(committed)
        return obs

    def infer(self, images, prompt: str, state, seed: int | None = None, committed=None) -> RemoteOutput:
        if self.failure() is not None:
            raise self._error
        message = packb(self._observation(images, prompt, state, seed, committed))
        t0 = time.perf_counter()
        try:
            self._ws.send(message)
            reply = self._ws.recv(timeout=self.timeout_s)
        except TimeoutError:
            raise self._fail(f"no answer within {self.timeout_s:g} s (--policy-timeout)") from None
        except websockets.ConnectionClosed as closed:
            raise self._fail(f"the connection was closed ({closed})") from None
        except OSError as err:
            raise self._fail(f"the link failed ({err})") from None
        round_trip_ms = (time.perf_counter() - t0) * 1e3
        if isinstance(reply, str):  # the server's error reply (ours keeps the connection; openpi's closes it)
            raise RemotePolicyError(f"policy server {self.url} refused the observation: {reply.strip()[:2000]}")
        try:
            out = unpackb(reply)
        except ObservationError as err:
            raise self._fail(f"unreadable reply ({err})") from None
        return self._output(out, round_trip_ms)

    def _output(self, out, round_trip_ms: float) -> RemoteOutput:
        try:
            actions, expert, probs, server = checked_reply(out, self.manifest, self.url)
        except ConfigError as err:  # a server that sends garbage once is not trusted with the next chunk either
            self._error = err
            self._ws.close()
            raise
        actions = self.wire.to_robot(actions)
        timings = {"round_trip": round_trip_ms}
        if "infer_ms" in server:
            timings["server_infer"] = server["infer_ms"]
        if "queue_ms" in server:
            timings["server_queue"] = server["queue_ms"]
        timings["total"] = round_trip_ms
        return RemoteOutput(actions, expert, probs, timings)

    def close(self) -> None:
        self._ws.close()
