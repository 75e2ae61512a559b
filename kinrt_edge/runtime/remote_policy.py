"""A policy on a server (``kinrt-edge serve``, or openpi's own websocket server) as the chunk executor's PolicyLike.

    policy = RemotePolicy("ws://gpu-box:8000", timeout_s=2.0)
    out = policy.infer(images, prompt, state)        # .actions (H, 14) absolute targets, .timings_ms["round_trip"]

Only inference runs remotely: the executor, the safety layer and the bridge stay on the robot computer, and the
executor measures the round trip as it measures local inference, so the delay it plans for includes the link.
The manifest comes from the server's metadata; a plain openpi server sends none, so then the bundle it serves must be
given (its horizon, control rate, image size, cameras). Images go as openpi's ALOHA clients send them (the DIYRobot's
camera names, uint8 CHW). A link that drops or an answer later than ``timeout_s`` makes the policy unusable:
``infer`` raises ``RemotePolicyError`` and so does ``failure()``, which the executor checks every tick, so the robot
is stopped and parked rather than run on.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import websockets
from websockets.protocol import State
from websockets.sync.client import connect

from kinrt_edge.core.errors import KinRTError, ObservationError, RemotePolicyError
from kinrt_edge.core.joints import CAMERA_ALIASES
from kinrt_edge.runtime.msgpack_numpy import packb, unpackb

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
            raise RemotePolicyError(f"the policy server at {url} sent metadata without {missing}; is it kinrt-edge serve of this version?")
        return cls(
            joint_names=tuple(metadata["joint_names"]),
            camera_names=tuple(metadata["camera_names"]),
            horizon=int(metadata["horizon"]),
            action_dim=int(metadata["action_dim"]),
            control_hz=float(metadata["control_hz"]),
            image_size=int(metadata["image_size"]),
            rtc=metadata.get("rtc"),
            task_prompts=metadata.get("task_prompts") or None,
        )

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
    def __init__(self, url: str, timeout_s: float = 2.0, bundle_manifest=None):
        if not url.startswith(("ws://", "wss://")):
            raise KinRTError(f"--policy {url}: give the server as ws://HOST:PORT (kinrt-edge serve, or an openpi policy server)")
        self.url, self.timeout_s = url, float(timeout_s)
        self._error: RemotePolicyError | None = None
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
            )
            metadata = unpackb(self._ws.recv(timeout=self.timeout_s))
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
            self.manifest = RemoteManifest.from_metadata(self.metadata, url)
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

    def _fail(self, message: str) -> RemotePolicyError:
        self._error = RemotePolicyError(f"policy server {self.url}: {message}; the robot was stopped")
        self._ws.close()
        return self._error

    def failure(self) -> RemotePolicyError | None:
        """The error that makes this policy unusable (link dropped, timed out), or None; cheap, checked every tick."""
        if self._error is None and self._ws.state in (State.CLOSING, State.CLOSED):
            why = f"code {self._ws.close_code}" + (f", {self._ws.close_reason}" if self._ws.close_reason else "")
            self._fail(f"the connection was closed ({why})")
        return self._error

    def _observation(self, images, prompt, state, seed, committed) -> dict:
        deg = self.units == "deg"
        convert = (lambda x: np.rad2deg(np.asarray(x, np.float32)).astype(np.float32)) if deg else (lambda x: np.asarray(x, np.float32))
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
        actions = np.asarray(out.get("actions") if isinstance(out, dict) else None, dtype=object)
        try:
            actions = actions.astype(np.float64)
        except (TypeError, ValueError):
            actions = np.zeros(0)
        dim = self.manifest.robot_dim
        if actions.ndim != 2 or actions.shape[1] != dim or len(actions) < 1 or not np.isfinite(actions).all():
            raise self._fail(f"the reply's actions are not a finite (H, {dim}) chunk (got shape {actions.shape})")
        if self.units == "deg":
            actions = np.deg2rad(actions)
        server = out.get("server_timing") or {}
        timings = {"round_trip": round_trip_ms}
        if "infer_ms" in server:
            timings["server_infer"] = float(server["infer_ms"])
        if "queue_ms" in server:
            timings["server_queue"] = float(server["queue_ms"])
        timings["total"] = round_trip_ms
        probs = np.asarray(out.get("router_probs", np.zeros(0)), np.float32)
        return RemoteOutput(actions, int(out.get("expert", -1)), probs, timings)

    def close(self) -> None:
        self._ws.close()
