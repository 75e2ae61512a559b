"""The observation and action transforms: the one definition training, the runtime and the parity check use.

    observation (uint8 camera images, prompt, joint state)
      -> images: resize-with-pad to S x S, channels first, scaled to [-1, 1]; a missing camera is masked
      -> state: normalized (openpi style), written into the prompt as 256-bin tokens (pi0.5) or fed as one token
      -> the prefix graph's inputs
    normalized (H, D) model actions
      -> unnormalized, then the state added back on the delta joints -> absolute joint targets

Normalization, per vector field (state, actions), with stats mean, std, q01, q99 (length D):
``quantile`` (pi0.5): (x - q01) / (q99 - q01 + 1e-6) * 2 - 1;  ``zscore`` (pi0): (x - mean) / (std + 1e-6).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import cv2
import numpy as np

from kinrt_edge.core.errors import ConfigError, ObservationError
from kinrt_edge.core.paligemma_tokenizer import PaliGemmaTokenizer
from kinrt_edge.core.tokenizer import Tokenizer

EPS = 1e-6


class _Mode(str, enum.Enum):
    @classmethod
    def parse(cls, value):
        """The member named by `value`; anything else is a ConfigError naming the valid ones (never a silent default)."""
        try:
            return cls(value)
        except ValueError:
            raise ConfigError(f"unknown {cls.WHAT} {value!r}; choose one of {[m.value for m in cls]}") from None


class NormMode(_Mode):
    QUANTILE = "quantile"  # pi0.5
    ZSCORE = "zscore"  # pi0
    WHAT = enum.nonmember("normalization mode")


class StateMode(_Mode):
    TOKENS = "tokens"  # pi0.5: discretized into the prompt
    LINEAR = "linear"  # one projected state token in the prefix (the prefix graph takes a `state` input)
    WHAT = enum.nonmember("state mode")


@dataclass(frozen=True, eq=False)
class NormStats:
    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray

    FIELDS = ("mean", "std", "q01", "q99")
    __hash__ = None  # arrays: mutable contents

    def __eq__(self, other) -> bool:
        if not isinstance(other, NormStats):
            return NotImplemented
        return all(np.array_equal(getattr(self, k), getattr(other, k)) for k in self.FIELDS)

    def problems(self, dim: int) -> list[str]:
        """What makes these stats unusable for vectors of length `dim`: wrong length, NaN/inf, or an empty
        range (a joint that never moved in the data would be divided by EPS: its normalized values explode)."""
        out = [f"{k} has shape {getattr(self, k).shape}, not ({dim},)" for k in self.FIELDS if getattr(self, k).shape != (dim,)]
        out = out or [f"{k} holds NaN/inf" for k in self.FIELDS if not np.isfinite(getattr(self, k)).all()]
        if not out and not (self.q99 > self.q01).all():
            out.append(f"q99 <= q01 at joints {np.flatnonzero(self.q99 <= self.q01).tolist()} (no range to normalize by)")
        if not out and not (self.std > 0).all():
            out.append(f"std <= 0 at joints {np.flatnonzero(self.std <= 0).tolist()}")
        return out

    @classmethod
    def from_dict(cls, d: dict) -> NormStats:
        return cls(*(np.asarray(d[k], dtype=np.float32) for k in cls.FIELDS))

    @classmethod
    def from_data(cls, x: np.ndarray) -> NormStats:
        x = np.asarray(x, dtype=np.float64).reshape(-1, np.shape(x)[-1])
        return cls(*(v.astype(np.float32) for v in (x.mean(0), x.std(0), np.quantile(x, 0.01, 0), np.quantile(x, 0.99, 0))))

    def to_dict(self) -> dict:
        return {k: [float(v) for v in getattr(self, k)] for k in self.FIELDS}

    def normalize(self, x: np.ndarray, mode: str | NormMode) -> np.ndarray:
        if NormMode.parse(mode) is NormMode.QUANTILE:
            return ((x - self.q01) / (self.q99 - self.q01 + EPS) * 2.0 - 1.0).astype(np.float32)
        return ((x - self.mean) / (self.std + EPS)).astype(np.float32)

    def unnormalize(self, y: np.ndarray, mode: str | NormMode) -> np.ndarray:
        if NormMode.parse(mode) is NormMode.QUANTILE:
            return ((y + 1.0) / 2.0 * (self.q99 - self.q01 + EPS) + self.q01).astype(np.float32)
        return (y * (self.std + EPS) + self.mean).astype(np.float32)


# ---------------------------------------------------------------------------------------------- images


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


def scale_images(images: np.ndarray) -> np.ndarray:
    """uint8 (..., S, S, 3) -> float32 (..., 3, S, S) in [-1, 1], any leading batch/camera axes."""
    return np.moveaxis(images, -1, -3).astype(np.float32) * (2.0 / 255.0) - 1.0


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
            tensor[i] = scale_images(resize_with_pad(images[name], size))
            mask[i] = True
    return tensor, mask


# ---------------------------------------------------------------------------------------------- state and actions


def check_state(state, dim: int) -> np.ndarray:
    state = np.asarray(state, dtype=np.float32)
    if state.shape != (dim,):
        raise ObservationError(f"robot state must have shape ({dim},), got {state.shape}")
    if not np.isfinite(state).all():
        raise ObservationError(f"robot state contains NaN/inf at joints {np.flatnonzero(~np.isfinite(state)).tolist()}")
    return state


def relative_to_state(actions: np.ndarray, state: np.ndarray, delta_mask) -> np.ndarray:
    """Absolute targets (..., H, D) -> the model's action space: delta joints relative to the state (..., D)."""
    mask = np.asarray(delta_mask, dtype=bool)
    out = np.array(actions, dtype=np.float32, copy=True)
    out[..., mask] -= np.asarray(state, dtype=np.float32)[..., None, mask]
    return out


def absolute_from_state(actions: np.ndarray, state: np.ndarray, delta_mask) -> np.ndarray:
    """The inverse of `relative_to_state`."""
    mask = np.asarray(delta_mask, dtype=bool)
    out = np.array(actions, dtype=np.float32, copy=True)
    out[..., mask] += np.asarray(state, dtype=np.float32)[..., None, mask]
    return out


@dataclass(frozen=True)
class ObservationTransform:
    """Everything between a robot observation and the graphs, for one policy (built from its manifest or checkpoint)."""

    camera_names: tuple[str, ...]
    image_size: int
    max_tokens: int
    tokenizer: Tokenizer | PaliGemmaTokenizer  # the same interface: tokenize, length, spec, vocab_size
    state_stats: NormStats
    action_stats: NormStats
    norm_mode: NormMode
    state_mode: StateMode
    delta_mask: tuple[bool, ...]  # one flag per robot joint: the robot's action dimension
    model_dim: int | None = None  # the model's action dimension (openpi pads to 32); None: the robot's

    def __post_init__(self):
        object.__setattr__(self, "norm_mode", NormMode.parse(self.norm_mode))
        object.__setattr__(self, "state_mode", StateMode.parse(self.state_mode))

    @classmethod
    def for_model(
        cls, config, tokenizer: Tokenizer | PaliGemmaTokenizer, state_stats: NormStats, action_stats: NormStats, delta_mask
    ) -> ObservationTransform:
        """The transforms of a model with this config (a KinRTConfig): what export, training and the runtime share."""
        return cls(
            camera_names=tuple(config.camera_names),
            image_size=config.image_size,
            max_tokens=config.max_tokens,
            tokenizer=tokenizer,
            state_stats=state_stats,
            action_stats=action_stats,
            norm_mode=config.norm_mode,
            state_mode=config.state_mode,
            delta_mask=tuple(bool(b) for b in delta_mask),
            model_dim=config.action_dim,
        )

    @property
    def action_dim(self) -> int:
        """The robot's action (and state) dimension; the model's may be larger (zero-padded, as openpi pads to 32)."""
        return len(self.delta_mask)

    @property
    def padded_dim(self) -> int:
        return self.model_dim or self.action_dim

    def pad(self, x: np.ndarray) -> np.ndarray:
        """Zero-pad the last axis from the robot's dimension to the model's (openpi's PadStatesAndActions)."""
        extra = self.padded_dim - x.shape[-1]
        return x if extra <= 0 else np.concatenate([x, np.zeros((*x.shape[:-1], extra), x.dtype)], -1)

    def prompt_tokens(self, prompt: str, normalized_state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The prompt as tokens; the normalized state goes in as bin tokens when the model reads it that way."""
        in_prompt = normalized_state if self.state_mode is StateMode.TOKENS else None
        return self.tokenizer.tokenize(prompt, self.max_tokens, in_prompt)

    def prefix_inputs(self, images: dict[str, np.ndarray], prompt: str, state: np.ndarray) -> dict[str, np.ndarray]:
        """Observation -> the prefix graph's inputs (unbatched)."""
        image_tensor, image_masks = images_to_tensor(images, self.camera_names, self.image_size)
        normalized_state = self.state_stats.normalize(check_state(state, self.action_dim), self.norm_mode)
        tokens, token_mask = self.prompt_tokens(prompt, normalized_state)
        feed = {"images": image_tensor, "image_masks": image_masks, "tokens": tokens, "token_mask": token_mask}
        if self.state_mode is StateMode.LINEAR:  # one projected token of the padded state (the prompt holds the real one)
            feed["state"] = self.pad(normalized_state)
        return feed

    def model_actions(self, chunks: np.ndarray, state: np.ndarray) -> np.ndarray:
        """Absolute target chunks (..., H, D) at states (..., D) -> normalized model actions (training targets)."""
        return self.pad(self.action_stats.normalize(relative_to_state(chunks, state, self.delta_mask), self.norm_mode))

    def action_prefix(self, committed: np.ndarray | None, state: np.ndarray, horizon: int) -> np.ndarray:
        """Absolute targets (d, robot dim) committed to the robot -> (horizon, model dim): their normalized model
        actions at this state first, zeros after (real-time chunking's committed prefix)."""
        prefix = np.zeros((horizon, self.padded_dim), np.float32)
        if committed is None or len(committed) == 0:
            return prefix
        committed = np.asarray(committed, np.float32)
        if committed.ndim != 2 or committed.shape[1] != self.action_dim or not np.isfinite(committed).all():
            raise ObservationError(
                f"committed actions of shape {committed.shape}, need ({len(committed)}, {self.action_dim}) finite targets"
            )
        prefix[: len(committed)] = self.model_actions(committed, state)
        return prefix

    def joint_targets(self, normalized: np.ndarray, state: np.ndarray) -> np.ndarray:
        """Normalized (H, model dim) output -> absolute joint targets (H, robot dim): the padding is dropped."""
        robot = np.asarray(normalized)[..., : self.action_dim]
        return absolute_from_state(self.action_stats.unnormalize(robot, self.norm_mode), state, self.delta_mask)
