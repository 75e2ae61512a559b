"""Observation transforms, mirrored on the way out: images and state in, actions out (openpi style)."""

from __future__ import annotations

import cv2
import numpy as np

from kinrt_edge.errors import ObservationError
from kinrt_edge.normalize import NormStats


def resize_with_pad(image: np.ndarray, size: int) -> np.ndarray:
    """uint8 HxWx3 -> uint8 size x size x 3: keep the aspect ratio (bilinear), pad black, centred."""
    if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3):
        desc = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise ObservationError(f"camera images must be uint8 arrays of shape HxWx3 (RGB), got {desc}")
    h, w = image.shape[:2]
    if h == 0 or w == 0:
        raise ObservationError(f"empty camera image of shape {image.shape}")
    scale = size / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    resized = image if (nh, nw) == (h, w) else cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR)
    out = np.zeros((size, size, 3), dtype=np.uint8)
    top, left = (size - nh) // 2, (size - nw) // 2
    out[top : top + nh, left : left + nw] = resized
    return out


def images_to_tensor(images: dict[str, np.ndarray], camera_names: tuple[str, ...], size: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-camera uint8 images -> (C, 3, S, S) float32 in [-1, 1] and a (C,) mask; missing cameras are masked."""
    unknown = sorted(set(images) - set(camera_names))
    if unknown:
        raise ObservationError(f"unknown cameras {unknown}; this policy takes {list(camera_names)}")
    if not any(name in images for name in camera_names):
        raise ObservationError(f"no camera image given; this policy takes {list(camera_names)}")
    tensor = np.zeros((len(camera_names), 3, size, size), dtype=np.float32)
    mask = np.zeros(len(camera_names), dtype=bool)
    for i, name in enumerate(camera_names):
        if name in images:
            img = resize_with_pad(images[name], size)
            tensor[i] = img.transpose(2, 0, 1).astype(np.float32) * (2.0 / 255.0) - 1.0
            mask[i] = True
    return tensor, mask


def check_state(state, dim: int) -> np.ndarray:
    state = np.asarray(state, dtype=np.float32)
    if state.shape != (dim,):
        raise ObservationError(f"robot state must have shape ({dim},), got {state.shape}")
    if not np.isfinite(state).all():
        raise ObservationError(f"robot state contains NaN/inf at joints {np.flatnonzero(~np.isfinite(state)).tolist()}")
    return state


def actions_to_joints(normalized: np.ndarray, stats: NormStats, mode: str, delta_mask: np.ndarray, state: np.ndarray) -> np.ndarray:
    """Normalized (H, D) model output -> absolute joint targets: unnormalize, then add the state back on delta joints."""
    actions = stats.unnormalize(normalized, mode)
    actions[:, delta_mask] += state[delta_mask]
    return actions
