"""The KinRT model configuration and its presets: written by `export/`, carried by the bundle manifest, read by the runtime."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from kinrt_edge.core import joints, tokenizer
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.transforms import NormMode, StateMode


@dataclass(frozen=True)
class KinRTConfig:
    # --- vision: a SigLIP-style ViT per camera, shared weights across cameras
    image_size: int = 224  # square input, resize-with-pad to this
    patch_size: int = 14
    vit_width: int = 1152
    vit_depth: int = 27
    vit_heads: int = 16
    vit_mlp_dim: int = 4304
    camera_names: tuple[str, ...] = joints.CAMERA_NAMES

    # --- prefix stream (Gemma-style): RMSNorm, MQA + RoPE, GeGLU
    width: int = 2048
    depth: int = 18  # layers of the Mixture-of-Transformers (both streams)
    num_heads: int = 8
    num_kv_heads: int = 1  # MQA
    head_dim: int = 256
    mlp_dim: int = 16384
    max_tokens: int = 200  # prompt tokens (text + discretized state)
    vocab_size: int = tokenizer.DEFAULT.vocab_size  # must equal the checkpoint tokenizer's
    rope_theta: float = 10_000.0

    # --- action-expert stream: same heads/head_dim as the prefix (joint attention), own widths
    expert_width: int = 1024
    expert_mlp_dim: int = 4096  # shared FFN and each routed expert FFN

    # --- Mixture-of-Experts in the action expert's FFN: 0.5*shared + 0.5*sum_k w_k*expert_k
    num_experts: int = 4  # 0 = dense baseline (no routed branch)
    top_k: int = 1
    router_type: str = "linear"  # "linear" (paper) or "mlp" (public code: Dense(width->hidden)+Dense(hidden->N))
    router_hidden: int = 1024
    router_temperature: float = 1.0
    router_noise_std: float = 0.0  # exploration noise on the logits, training only

    # --- actions and state
    horizon: int = 50  # H
    action_dim: int = joints.NUM_JOINTS  # D
    state_mode: str = "tokens"  # "tokens": pi0.5 discretized state in the prompt; "linear": one projected prefix token
    norm_mode: str = "quantile"  # "quantile" (pi0.5) or "zscore" (pi0)
    action_mode: str = "delta"  # "delta": arm joints relative to the current state, grippers absolute; or "absolute"
    control_hz: float = 20.0

    # --- flow-matching time embedding (pi0.5)
    time_min_period: float = 4e-3
    time_max_period: float = 4.0

    # --- which of openpi's two action experts: "pi05" (time through adaRMS; the state in the prompt, or as one prefix
    # token with state_mode="linear") or "pi0" (a state token first in the suffix, actions and time mixed by
    # action_time_mlp, plain RMSNorm; state_mode="linear")
    architecture: str = "pi05"

    # --- training-time real-time chunking (arXiv 2512.05964): trained with the first d <= rtc_max_delay actions of a
    # chunk given clean, at flow time 0, and left out of the loss; 0 = not trained that way (inpainting at run time)
    rtc_max_delay: int = 0

    def __post_init__(self):
        checks = {
            "router_type": self.router_type in ("linear", "mlp"),
            "state_mode": self.state_mode in {m.value for m in StateMode},
            "norm_mode": self.norm_mode in {m.value for m in NormMode},
            "action_mode": self.action_mode in ("delta", "absolute"),
            "num_heads % num_kv_heads": self.num_heads % self.num_kv_heads == 0,
            "image_size % patch_size": self.image_size % self.patch_size == 0,
            "vit_width % vit_heads": self.vit_width % self.vit_heads == 0,
            "top_k <= num_experts": self.num_experts == 0 or 1 <= self.top_k <= self.num_experts,
            "head_dim even (RoPE)": self.head_dim % 2 == 0,
            "architecture": self.architecture in ("pi05", "pi0"),
            "pi0 takes state_mode linear": self.architecture == "pi05" or self.state_mode == "linear",
            "0 <= rtc_max_delay < horizon": 0 <= self.rtc_max_delay < self.horizon,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ConfigError(f"invalid KinRT config ({', '.join(bad)}): {self}")

    @property
    def tokens_per_image(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def prompt_state_tokens(self) -> int:
        """State bins written into the prompt: one per joint when the state goes in as tokens, else none."""
        return self.action_dim if self.state_mode == "tokens" else 0

    @property
    def prefix_state_token(self) -> bool:
        """pi0.5 with state_mode="linear" gives the state one prefix token; pi0 puts it first in the suffix instead."""
        return self.state_mode == "linear" and self.architecture == "pi05"

    @property
    def prefix_len(self) -> int:
        """Entries of the prefix K/V cache: image and prompt tokens, and one for a state token. pi0's state token
        (first in the suffix) sees only the prefix and itself, so its K/V are fixed per observation: the prefix
        graph appends them to the cache, and the expert graphs run the actions alone against it."""
        state_token = 1 if self.state_mode == "linear" else 0
        return len(self.camera_names) * self.tokens_per_image + self.max_tokens + state_token

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["camera_names"] = list(self.camera_names)
        for name, default in ADDED_FIELDS.items():  # left out at their default: what older files hold, byte for byte
            if d[name] == default:
                del d[name]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> KinRTConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown config keys {unknown}; was this written by a newer kinrt-edge?")
        d = dict(d)
        if "camera_names" in d:
            d["camera_names"] = tuple(d["camera_names"])
        return cls(**d)


# Fields added after bundles and checkpoints were first written: omitted from to_dict at their default, so the
# manifests, checkpoints and sealed contract digests written before they existed stay what they were.
ADDED_FIELDS = {"architecture": "pi05", "rtc_max_delay": 0}

ROUTINGS = ("kinrt", "implicit", "dense")  # how `kinrt-edge train` trains the router: supervised, implicitly, or no experts

PRESETS: dict[str, dict] = {
    # Tests: exports in seconds.
    "tiny": dict(
        image_size=32,
        patch_size=8,
        vit_width=32,
        vit_depth=1,
        vit_heads=2,
        vit_mlp_dim=64,
        width=64,
        depth=2,
        num_heads=2,
        num_kv_heads=1,
        head_dim=16,
        mlp_dim=128,
        max_tokens=64,  # every DIYRobot paraphrase (core/tasks.py) with the template and 14 state tokens (tests/test_paraphrases.py)
        expert_width=32,
        expert_mlp_dim=64,
        router_type="mlp",
        router_hidden=32,
    ),
    # The embedded demo: small images, few tokens, narrow widths; a whole chunk well under 100 ms on 2 cores.
    # Sized so `kinrt-edge train` runs thousands of steps in an hour on 2 cores (~0.6 GFLOP per sample,
    # forward + backward): 16 tokens per camera, 64 prompt tokens (every paraphrase of the DIYRobot's prompts fits with
    # the template and 14 state tokens, tests/test_paraphrases.py; the shipped bundle was trained at 48 on the demo prompts).
    "demo": dict(
        image_size=64,
        patch_size=16,
        vit_width=64,
        vit_depth=2,
        vit_heads=2,
        vit_mlp_dim=128,
        width=128,
        depth=3,
        num_heads=2,
        num_kv_heads=1,
        head_dim=64,
        mlp_dim=512,
        max_tokens=64,
        expert_width=64,
        expert_mlp_dim=256,
        router_type="mlp",
        router_hidden=64,
    ),
    # The paper's widths (SigLIP So400m/14 @224, Gemma-2B prefix, Gemma-300M action expert, 18 layers).
    "paper": dict(),
}


def preset(name: str, layers: int | None = None, **overrides) -> KinRTConfig:
    """A preset config; ``layers`` reduces both the ViT and the MoT depth (for paper widths on a small machine)."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    values = {**PRESETS[name], **overrides}
    if layers is not None:
        values.update(depth=layers, vit_depth=layers)
    return KinRTConfig(**values)
