"""The exported graphs' interface: input and output names, and the shapes a model config implies.

Defined once: the export names the graphs' tensors with these, the runtime feeds and reads them by
them, and a bundle's manifest is checked against the shapes its own config says the graphs must have.

    prefix:  images (C, 3, S, S) float, image_masks (C,) bool, tokens (L,) int64, token_mask (L,) bool, [state (D,) float]
             -> prefix_k, prefix_v (layers, kv heads, P, head dim) float, prefix_mask (P,) bool,
                router_probs (N,) float, expert () int64
    expert:  noise (H, D) float, prefix_k, prefix_v, prefix_mask, action_prefix (H, D) float, delay () int64
             -> actions (H, D) float
             (real-time chunking: the first `delay` actions are committed, `action_prefix` holds them normalized;
             bundles exported before it have no `rtc` in their manifest and take the first four inputs only)
    merged experts (optional, two experts or more): an expert graph's inputs, expert () int64 -> actions (H, D) float
"""

from __future__ import annotations

from dataclasses import dataclass

from kinrt_edge.core.transforms import StateMode

PREFIX_INPUTS: tuple[str, ...] = ("images", "image_masks", "tokens", "token_mask")
STATE_INPUT = "state"  # a fifth prefix input when the model reads the state as one projected token
PREFIX_OUTPUTS: tuple[str, ...] = ("prefix_k", "prefix_v", "prefix_mask", "router_probs", "expert")
CACHE_INPUTS: tuple[str, ...] = ("prefix_k", "prefix_v", "prefix_mask")  # the prefix graph's outputs, fed to every step
RTC_INPUTS: tuple[str, ...] = ("action_prefix", "delay")
EXPERT_INPUTS: tuple[str, ...] = ("noise", *CACHE_INPUTS, *RTC_INPUTS)
LEGACY_EXPERT_INPUTS: tuple[str, ...] = EXPERT_INPUTS[:4]  # before real-time chunking
EXPERT_OUTPUTS: tuple[str, ...] = ("actions",)
EXPERT_INDEX_INPUT = "expert"  # the merged expert graph's extra input: which expert runs (the prefix graph's output)
DTYPES = ("float", "bool", "int64")


@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple[int, ...]
    dtype: str  # one of DTYPES


@dataclass(frozen=True)
class GraphSpec:
    file: str  # a file name inside the bundle folder
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]


def expert_feed(noise, prefix_k, prefix_v, prefix_mask, action_prefix=None, delay: int = 0) -> dict:
    """An expert graph's inputs by name (numpy); nothing committed unless ``action_prefix`` (H, D) and ``delay`` say so."""
    import numpy as np

    prefix = np.zeros_like(noise) if action_prefix is None else action_prefix
    return dict(zip(EXPERT_INPUTS, (noise, prefix_k, prefix_v, prefix_mask, prefix, np.asarray(delay, np.int64))))


def prefix_input_names(state_mode: str | StateMode) -> tuple[str, ...]:
    return PREFIX_INPUTS + ((STATE_INPUT,) if StateMode.parse(state_mode) is StateMode.LINEAR else ())


def expected_io(config, rtc: bool = True) -> dict[str, tuple[TensorSpec, ...]]:
    """The IO a KinRTConfig implies: {"prefix inputs": ..., "prefix outputs": ..., "expert inputs": ..., "expert outputs": ...}.
    ``rtc``: the expert graphs take the committed action prefix and the delay (every bundle exported since)."""
    C, S, L = len(config.camera_names), config.image_size, config.max_tokens
    H, D, P = config.horizon, config.action_dim, config.prefix_len
    kv = (config.depth, config.num_kv_heads, P, config.head_dim)
    prefix_in = [
        TensorSpec("images", (C, 3, S, S), "float"),
        TensorSpec("image_masks", (C,), "bool"),
        TensorSpec("tokens", (L,), "int64"),
        TensorSpec("token_mask", (L,), "bool"),
    ]
    if StateMode.parse(config.state_mode) is StateMode.LINEAR:
        prefix_in.append(TensorSpec(STATE_INPUT, (D,), "float"))
    shared = (TensorSpec("prefix_k", kv, "float"), TensorSpec("prefix_v", kv, "float"), TensorSpec("prefix_mask", (P,), "bool"))
    routes = max(config.num_experts, 1)  # a dense model has one "expert"
    return {
        "prefix inputs": tuple(prefix_in),
        "prefix outputs": (*shared, TensorSpec("router_probs", (routes,), "float"), TensorSpec("expert", (), "int64")),
        "expert inputs": (
            TensorSpec("noise", (H, D), "float"),
            *shared,
            *((TensorSpec("action_prefix", (H, D), "float"), TensorSpec("delay", (), "int64")) if rtc else ()),
        ),
        "expert outputs": (TensorSpec("actions", (H, D), "float"),),
    }


def merged_expert_inputs(expert_inputs: tuple[TensorSpec, ...]) -> tuple[TensorSpec, ...]:
    """The merged expert graph's inputs: an expert graph's, then which expert."""
    return (*expert_inputs, TensorSpec(EXPERT_INDEX_INPUT, (), "int64"))
