"""One inference request as a client sends it -> what ``Policy.infer`` takes, every key checked.

The observation is openpi's ALOHA-style map, which the DIYRobot's client also sends::

    {"images": {"cam_high": uint8 (3, H, W), "cam_left_wrist": ..., "cam_right_wrist": ...},
     "state": float (14,), "prompt": "pick up the box",
     "committed": float (d, 14), optional: the actions the robot runs before this chunk (real-time chunking),
     "seed": int, optional: fixes the sampling noise}

Cameras go by the model's slot names or the DIYRobot's aliases (kinrt_edge/core/joints.py), channels first (CHW, as
openpi sends them) or last (HWC); cameras the policy does not take (ALOHA's ``cam_low``, ``images_prev``) are ignored,
a camera the policy takes but the client did not send is masked, as the robot loop masks a stalled camera. The state
and the committed actions arrive in the client's units and are converted to the robot's (``wire``, a
kinrt_edge/core/units.py conversion: degrees for arm joints, a gripper's motor angle through the motor table).
Every problem is one ``ObservationError`` naming the key, what was expected and what came.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinrt_edge.core.errors import ObservationError
from kinrt_edge.core.joints import CAMERA_ALIASES
from kinrt_edge.core.units import UnitConversion
from kinrt_edge.runtime.array_bounds import MAX_IMAGE_SIDE

MAX_ROWS = 1024  # a list of any length (committed actions: a policy's max_delay, below its horizon) holds at most this


@dataclass
class Request:
    images: dict[str, np.ndarray]  # model slot -> uint8 (H, W, 3)
    prompt: str
    state: np.ndarray  # (robot dim,) float32, the robot's units (rad, grippers in metres)
    committed: np.ndarray | None  # (d, robot dim) float32, the robot's units
    seed: int | None
    masked_cameras: list[str]  # slots the policy takes that the request did not fill
    ignored_cameras: list[str]  # keys under "images" the policy does not take


def _describe(value) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype} array of shape {value.shape}"
    return type(value).__name__


def float_array(value, key: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """A float array (or a list of numbers, as JSON sends them) of ``shape`` (None: any size), finite, as float32."""
    want = "(" + ", ".join("d" if n is None else str(n) for n in shape) + ("," if len(shape) == 1 else "") + ")"
    if isinstance(value, list | tuple):
        _check_lengths(value, key, shape, want)
        flat = np.asarray(value, dtype=object).ravel() if value else np.zeros(0)
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in flat):
            raise ObservationError(
                f"{key}: expected numbers of shape {want}, got a list holding {sorted({type(v).__name__ for v in flat})}"
            )
        value = np.asarray(value, dtype=np.float64)
    if not isinstance(value, np.ndarray) or value.dtype.kind != "f":
        raise ObservationError(f"{key}: expected a float array of shape {want}, got {_describe(value)}")
    if value.ndim != len(shape) or any(n is not None and n != m for n, m in zip(shape, value.shape)):
        raise ObservationError(f"{key}: expected shape {want}, got {value.shape}")
    if not np.isfinite(value).all():
        raise ObservationError(f"{key}: holds NaN or inf")
    return value.astype(np.float32)


def _check_lengths(value, key: str, shape: tuple[int | None, ...], want: str) -> None:
    """Nested lists' lengths against ``shape`` by len() alone, before numpy walks them: a list of millions of numbers
    is refused at once (an exact size that differs is left to the shape check, which says more)."""
    level = [value]
    for n in shape:
        limit = MAX_ROWS if n is None else n
        longest = max((len(v) for v in level if isinstance(v, list | tuple)), default=0)
        if longest > limit:
            raise ObservationError(f"{key}: expected shape {want}, got a list of {longest} items")
        level = [x for v in level if isinstance(v, list | tuple) for x in v]
    if any(isinstance(v, list | tuple) for v in level):
        raise ObservationError(f"{key}: expected shape {want}, got lists nested more than {len(shape)} deep")


def to_robot_units(x: np.ndarray, wire: UnitConversion | None) -> np.ndarray:
    return x if wire is None or wire.identity else wire.to_robot(x).astype(np.float32)


def image_hwc(value, key: str) -> np.ndarray:
    """A uint8 image, CHW or HWC with 3 channels -> HWC."""
    if not isinstance(value, np.ndarray) or value.dtype != np.uint8 or value.ndim != 3 or 3 not in (value.shape[0], value.shape[-1]):
        raise ObservationError(f"{key}: expected a uint8 RGB image of shape (3, H, W) or (H, W, 3), got {_describe(value)}")
    image = value if value.shape[-1] == 3 else np.moveaxis(value, 0, -1)
    h, w = image.shape[:2]
    if not (0 < h <= MAX_IMAGE_SIDE and 0 < w <= MAX_IMAGE_SIDE):
        raise ObservationError(f"{key}: an image of {h}x{w} pixels; each side must be 1 to {MAX_IMAGE_SIDE}")
    return np.ascontiguousarray(image)


def parse_images(images, camera_names: tuple[str, ...]) -> tuple[dict[str, np.ndarray], list[str]]:
    names = ", ".join(f"{alias} ({slot})" for alias, slot in CAMERA_ALIASES.items() if slot in camera_names)
    if not isinstance(images, dict):
        raise ObservationError(f"images: expected a map of camera name -> uint8 image ({names}), got {_describe(images)}")
    out: dict[str, np.ndarray] = {}
    ignored = []
    for key, value in images.items():
        slot = CAMERA_ALIASES.get(key, key) if isinstance(key, str) else None
        if slot not in camera_names:
            ignored.append(str(key))
            continue
        if slot in out:
            raise ObservationError(f"images: camera {slot} is given twice (as {key} and by its other name)")
        out[slot] = image_hwc(value, f"images.{key}")
    if not out:
        raise ObservationError(f"images: none of the policy's cameras is among {sorted(map(str, images))}; send {names or camera_names}")
    return out, ignored


def parse_request(obs, manifest, wire: UnitConversion | None = None) -> Request:
    """Check one observation against the policy's manifest (cameras, robot dimension, real-time chunking); ``wire``:
    the client's units from the robot's (None: the robot's own)."""
    if not isinstance(obs, dict):
        raise ObservationError(f"a request is a map of observation keys (images, state, prompt), got {_describe(obs)}")
    missing = [k for k in ("images", "state", "prompt") if k not in obs]
    if missing:
        raise ObservationError(f"missing keys {missing}; a request holds images, state and prompt (got keys {sorted(map(str, obs))})")
    dim = manifest.robot_dim
    state = to_robot_units(float_array(obs["state"], "state", (dim,)), wire)
    prompt = obs["prompt"]
    if isinstance(prompt, bytes):
        prompt = prompt.decode("utf-8", errors="replace")
    if not isinstance(prompt, str) or not prompt.strip():
        raise ObservationError(
            f"prompt: expected the instruction as non-empty text, got {_describe(prompt) if not isinstance(prompt, str) else repr(prompt)}"
        )
    images, ignored = parse_images(obs["images"], tuple(manifest.camera_names))
    committed = obs.get("committed")
    if committed is not None:
        committed = to_robot_units(float_array(committed, "committed", (None, dim)), wire)
        max_delay = 0 if manifest.rtc is None else int(manifest.rtc["max_delay"])
        if len(committed) > max_delay:
            raise ObservationError(f"committed: {len(committed)} actions, this policy takes at most {max_delay} (its max_delay)")
    seed = obs.get("seed")
    if isinstance(seed, np.integer):
        seed = int(seed)
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool) or seed < 0):
        raise ObservationError(f"seed: expected a non-negative integer, got {_describe(seed)} {seed!r}"[:300])
    masked = [c for c in manifest.camera_names if c not in images]
    return Request(images, prompt, state, committed, seed, masked, ignored)
