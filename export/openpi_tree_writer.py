"""A random openpi / KinRT JAX checkpoint of any size, written with Orbax: what the import reads, for tests and for
measuring the full-size export on the machine at hand (no real checkpoint can be downloaded here).

    python -m export.openpi_tree_writer OUT [--size full|dummy] [--experts 4] [--dtype bfloat16] [--seed 0]

writes ``OUT/<step>/params`` (the leaf names and shapes of ``../shared/reference/kinrt-code-facts.md`` section 2:
openpi's tree plus KinRT's ``moe_1/expert_<k>`` and ``global_router_1``) and ``OUT/<step>/assets/<asset_id>/
norm_stats.json``. ``leaf_shapes(config)`` is the inverse of ``openpi_checkpoint.infer_config``. Weights are drawn
leaf by leaf (std 1/sqrt(fan-in), so activations stay in range through 18 layers) and stored as bf16, as upstream
serves its checkpoints.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from kinrt_edge.core.config import KinRTConfig

LLM, IMG = "PaliGemma/llm", "PaliGemma/img"
ENC = f"{IMG}/Transformer/encoderblock"


def full_size(num_experts: int = 4) -> KinRTConfig:
    """KinRT's full model: SigLIP So400m/14 at 224 px, PaliGemma's gemma_2b (vocabulary 257,152) + gemma_300m expert."""
    return KinRTConfig(
        image_size=224, patch_size=14, vit_width=1152, vit_depth=27, vit_heads=16, vit_mlp_dim=4304,
        width=2048, depth=18, num_heads=8, num_kv_heads=1, head_dim=256, mlp_dim=16_384, max_tokens=200,
        vocab_size=257_152, expert_width=1024, expert_mlp_dim=4096, horizon=50, action_dim=32,
        state_mode="tokens", norm_mode="quantile", action_mode="delta",
        num_experts=num_experts, top_k=1, router_type="mlp", router_hidden=1024,
    )  # fmt: skip


def dummy_size(num_experts: int = 4) -> KinRTConfig:
    """openpi's "dummy" Gemma (64 wide, 4 deep) with a two-layer SigLIP: what openpi's own tests build."""
    return dataclasses.replace(
        full_size(num_experts), vit_width=32, vit_depth=2, vit_heads=2, vit_mlp_dim=128, width=64, depth=4,
        head_dim=16, mlp_dim=128, vocab_size=1024, expert_width=64, expert_mlp_dim=128, router_hidden=64,
    )  # fmt: skip


def leaf_shapes(c: KinRTConfig) -> dict[str, tuple[int, ...]]:
    """Every leaf of a pi0.5 / KinRT params tree for config ``c``, by path."""
    vw, vd, vh, W, L, E = c.vit_width, c.vit_depth, c.vit_heads, c.width, c.depth, c.expert_width
    H, K, hd = c.num_heads, c.num_kv_heads, c.head_dim
    shapes = {
        f"{IMG}/embedding/kernel": (c.patch_size, c.patch_size, 3, vw),
        f"{IMG}/embedding/bias": (vw,),
        f"{IMG}/pos_embedding": (1, (c.image_size // c.patch_size) ** 2, vw),
        f"{IMG}/Transformer/encoder_norm/scale": (vw,),
        f"{IMG}/Transformer/encoder_norm/bias": (vw,),
        f"{IMG}/head/kernel": (vw, W),
        f"{IMG}/head/bias": (W,),
        f"{ENC}/MlpBlock_0/Dense_0/kernel": (vd, vw, c.vit_mlp_dim),
        f"{ENC}/MlpBlock_0/Dense_0/bias": (vd, c.vit_mlp_dim),
        f"{ENC}/MlpBlock_0/Dense_1/kernel": (vd, c.vit_mlp_dim, vw),
        f"{ENC}/MlpBlock_0/Dense_1/bias": (vd, vw),
        f"{ENC}/MultiHeadDotProductAttention_0/out/kernel": (vd, vh, vw // vh, vw),
        f"{ENC}/MultiHeadDotProductAttention_0/out/bias": (vd, vw),
        f"{LLM}/embedder/input_embedding": (c.vocab_size, W),
        f"{LLM}/final_norm/scale": (W,),
        f"{LLM}/final_norm_1/Dense_0/kernel": (E, 3 * E),
        f"{LLM}/final_norm_1/Dense_0/bias": (3 * E,),
        "action_in_proj/kernel": (c.action_dim, E),
        "action_in_proj/bias": (E,),
        "action_out_proj/kernel": (E, c.action_dim),
        "action_out_proj/bias": (c.action_dim,),
        "time_mlp_in/kernel": (E, E),
        "time_mlp_in/bias": (E,),
        "time_mlp_out/kernel": (E, E),
        "time_mlp_out/bias": (E,),
    }
    for ln in ("LayerNorm_0", "LayerNorm_1"):
        shapes[f"{ENC}/{ln}/scale"] = shapes[f"{ENC}/{ln}/bias"] = (vd, vw)
    for p in ("query", "key", "value"):
        shapes[f"{ENC}/MultiHeadDotProductAttention_0/{p}/kernel"] = (vd, vw, vh, vw // vh)
        shapes[f"{ENC}/MultiHeadDotProductAttention_0/{p}/bias"] = (vd, vh, vw // vh)
    for sfx, width, mlp in (("", W, c.mlp_dim), ("_1", E, c.expert_mlp_dim)):
        shapes[f"{LLM}/layers/attn/q_einsum{sfx}/w"] = (L, H, width, hd)
        shapes[f"{LLM}/layers/attn/kv_einsum{sfx}/w"] = (L, 2, K, width, hd)
        shapes[f"{LLM}/layers/attn/attn_vec_einsum{sfx}/w"] = (L, H, hd, width)
        shapes[f"{LLM}/layers/mlp{sfx}/gating_einsum"] = (L, 2, width, mlp)
        shapes[f"{LLM}/layers/mlp{sfx}/linear"] = (L, mlp, width)
    for norm in ("pre_attention_norm", "pre_ffw_norm"):
        shapes[f"{LLM}/layers/{norm}/scale"] = (L, W)
        shapes[f"{LLM}/layers/{norm}_1/Dense_0/kernel"] = (L, E, 3 * E)
        shapes[f"{LLM}/layers/{norm}_1/Dense_0/bias"] = (L, 3 * E)
    for k in range(c.num_experts):
        shapes[f"{LLM}/layers/moe_1/expert_{k}/gating_einsum"] = (L, 2, E, c.expert_mlp_dim)
        shapes[f"{LLM}/layers/moe_1/expert_{k}/linear"] = (L, c.expert_mlp_dim, E)
    if c.num_experts:
        shapes[f"{LLM}/global_router_1/context_proj/kernel"] = (W, c.router_hidden)
        shapes[f"{LLM}/global_router_1/context_proj/bias"] = (c.router_hidden,)
        shapes[f"{LLM}/global_router_1/router/kernel"] = (c.router_hidden, c.num_experts)
    return shapes


def _fan_in(name: str, shape: tuple[int, ...]) -> int:
    """How many inputs each output of a weight sums (its std is 1/sqrt of that); 0 for biases, norms, positions."""
    last = name.rsplit("/", 2)
    if last[-1] in ("bias", "scale", "pos_embedding", "input_embedding"):
        return 0
    if last[-2] in ("attn_vec_einsum", "attn_vec_einsum_1", "out"):  # (.., heads, hd, width): sums heads x hd
        return shape[-3] * shape[-2]
    if last[-2] in ("query", "key", "value"):  # SigLIP (depth, width, heads, hd)
        return shape[-3]
    if last[-2] == "embedding":  # conv stem (p, p, 3, width)
        return shape[0] * shape[1] * shape[2]
    return shape[-2]  # Dense (.., in, out), q/kv einsum (.., width, hd), gating (.., 2, width, hidden), linear (.., hidden, width)


def random_leaf(name: str, shape: tuple[int, ...], rng: np.random.Generator, dtype) -> np.ndarray:
    fan_in = _fan_in(name, shape)
    scale = 1.0 / np.sqrt(fan_in) if fan_in else (1.0 / np.sqrt(shape[-1]) if name.endswith("input_embedding") else 0.05)
    return (rng.standard_normal(shape, dtype=np.float32) * np.float32(scale)).astype(dtype)


def write_tree(out: Path, config: KinRTConfig, *, step: int = 0, seed: int = 0, dtype: str = "bfloat16", asset_id: str = "random",
               robot_dim: int = 14) -> Path:  # fmt: skip
    """Write ``out/<step>/params`` (Orbax, openpi's layout: ``{"params": tree}``) and its norm stats; returns the step dir."""
    import ml_dtypes
    import orbax.checkpoint as ocp

    np_dtype = ml_dtypes.bfloat16 if dtype == "bfloat16" else np.dtype(dtype)
    rng = np.random.default_rng(seed)
    tree: dict = {}
    for name, shape in leaf_shapes(config).items():
        node = tree
        *parents, leaf = name.split("/")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = random_leaf(name, shape, rng, np_dtype)
    step_dir = Path(out) / str(step)
    with ocp.PyTreeCheckpointer() as checkpointer:
        checkpointer.save((step_dir / "params").absolute(), {"params": tree})
    del tree
    stats = {part: _norm_stats(robot_dim, rng) for part in ("state", "actions")}
    assets = step_dir / "assets" / asset_id
    assets.mkdir(parents=True)
    (assets / "norm_stats.json").write_text(json.dumps({"norm_stats": stats}))
    return step_dir


def _norm_stats(dim: int, rng: np.random.Generator) -> dict:
    mean = rng.uniform(-0.5, 0.5, dim)
    std = rng.uniform(0.2, 0.6, dim)
    return {"mean": mean.tolist(), "std": std.tolist(), "q01": (mean - 2 * std).tolist(), "q99": (mean + 2 * std).tolist()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path, help="folder to write <step>/params and <step>/assets into (must not exist)")
    parser.add_argument("--size", choices=("full", "dummy"), default="full")
    parser.add_argument("--experts", type=int, default=4, help="KinRT experts (0: dense pi0.5)")
    parser.add_argument("--dtype", choices=("bfloat16", "float32"), default="bfloat16")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    config = (full_size if args.size == "full" else dummy_size)(args.experts)
    count = sum(int(np.prod(s)) for s in leaf_shapes(config).values())
    print(f"writing {count / 1e9:.2f} B parameters ({args.dtype}) to {args.out}")
    step = write_tree(args.out, config, seed=args.seed, dtype=args.dtype)
    print(f"wrote {step}")


if __name__ == "__main__":
    main()
