"""The served policy, shared by both wire protocols: the metadata sent on connect, and one inference at a time.

Every connection's requests go through one single-thread worker: inferences never overlap (ONNX Runtime already
uses the cores for one), and requests are run in the order they arrived, whichever client sent them. The worker takes
only requests that passed their checks: decoding and checking (``prepare``) run in the connection's own thread. The
reply is the policy's output in the client's units plus openpi's ``server_timing``. Units are converted at one boundary
(kinrt_edge/core/units.py): the policy runs in its bundle's units behind ``with_robot_units``, and the client's
(``--units``) are converted from and to the robot's, a gripper's motor angle through the motor table.
"""

from __future__ import annotations

import asyncio
import logging
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from firmware_bridge.motor_table import MotorTable
from kinrt_edge import __version__
from kinrt_edge.core.errors import KinRTError
from kinrt_edge.core.joints import CAMERA_ALIASES
from kinrt_edge.core.manifest import UNITS
from kinrt_edge.core.units import UnitConversion, with_robot_units
from kinrt_edge.serving.request import Request, parse_request

log = logging.getLogger("kinrt_edge.serving")
SERVER_NAME = "kinrt-edge"  # metadata["server"]: how a remote executor tells this server from a plain openpi one


class RequestError(Exception):
    """A request that got an error reply; the connection and the server go on."""


def server_metadata(manifest, units: str) -> dict:
    """What a remote executor needs to drive a robot with this policy (kinrt_edge/runtime/remote_policy.py)."""
    rtc = None if manifest.rtc is None else {"method": str(manifest.rtc["method"]), "max_delay": int(manifest.rtc["max_delay"])}
    return {
        "server": SERVER_NAME,
        "version": __version__,
        "joint_names": list(manifest.joint_names),
        "camera_names": list(manifest.camera_names),
        "camera_aliases": {alias: slot for alias, slot in CAMERA_ALIASES.items() if slot in manifest.camera_names},
        "horizon": int(manifest.horizon),
        "action_dim": int(manifest.action_dim),
        "robot_dim": int(manifest.robot_dim),
        "control_hz": float(manifest.control_hz),
        "image_size": int(manifest.image_size),
        "max_tokens": int(manifest.max_tokens),
        "rtc": rtc,
        "max_delay": 0 if rtc is None else rtc["max_delay"],
        "units": units,
        "task_prompts": dict(manifest.task_prompts or {}),
    }


class PolicyService:
    def __init__(self, policy, units: str = "rad", table: MotorTable | None = None):
        """``units``: the client's; ``table``: the motor table whose gripper scale maps finger travel to motor angle
        (default: the shipped one)."""
        if units not in UNITS:
            raise KinRTError(
                f"--units {units}: choose rad (radians, grippers in metres) or deg (degrees, grippers as motor angle in degrees)"
            )
        table = MotorTable.default() if table is None else table
        self.policy, self.units = with_robot_units(policy, table), units  # the policy now takes and returns robot units
        self.wire = UnitConversion.for_table(units, policy.manifest.joint_names, table)
        self.metadata = server_metadata(policy.manifest, units)
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="kinrt-serve")

    def prepare(self, obs) -> Request:
        """Check and convert one observation (in the connection's own thread, never the worker: a request that takes
        long to check or is refused delays no other client); ``RequestError`` with one clear message otherwise."""
        try:
            return parse_request(obs, self.policy.manifest, self.wire)
        except KinRTError as err:
            raise RequestError(str(err)) from None
        except Exception as err:  # a request no check foresaw must not take the server down
            log.exception("request failed")
            raise RequestError(f"internal error on this request ({type(err).__name__}: {str(err)[:300]}); the server goes on") from None

    def infer(self, request: Request, submitted: float | None = None) -> dict:
        """One checked request -> the reply map (runs in the worker)."""
        started = time.perf_counter()
        try:
            out = self.policy.infer(request.images, request.prompt, request.state, seed=request.seed, committed=request.committed)
        except KinRTError as err:
            raise RequestError(str(err)) from None
        except Exception as err:
            log.exception("inference failed")
            raise RequestError(f"internal error on this request ({type(err).__name__}: {str(err)[:300]}); the server goes on") from None
        timing = {"infer_ms": (time.perf_counter() - started) * 1e3}
        if submitted is not None:
            timing["queue_ms"] = (started - submitted) * 1e3  # waiting behind other clients' inferences
        return {
            "actions": self.wire.to_bundle(out.actions),
            "expert": int(out.expert),
            "router_probs": np.asarray(out.router_probs, np.float32),
            "policy_timing": {k: float(v) for k, v in out.timings_ms.items()},
            "masked_cameras": request.masked_cameras,
            "server_timing": timing,
        }

    async def infer_async(self, request: Request) -> dict:
        return await asyncio.get_running_loop().run_in_executor(self._worker, self.infer, request, time.perf_counter())

    def close(self) -> None:
        self._worker.shutdown(wait=True)
