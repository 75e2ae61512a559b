"""openpi / KinRT JAX checkpoints: an Orbax ``<step>/params`` tree read into this repository's KinRTPolicy.

    step = Path("checkpoints/kinrt_full_diyrobot/exp/8000")
    params = read_params(step)                     # {"PaliGemma/llm/layers/attn/q_einsum/w": array, ...}
    config = infer_config(params)                  # widths, depth, heads, experts, router form: from the shapes
    policy = load_policy(params, config)           # every leaf mapped, or OpenpiImportError naming the leaves

openpi's pi0.5 and the public KinRT code (its fork of openpi) share one parameter tree
(``../shared/reference/kinrt-code-facts.md`` section 2): SigLIP under ``PaliGemma/img``, the two
Gemma streams under ``PaliGemma/llm`` with the action expert's leaves suffixed ``_1`` and a leading
depth axis (``nn.scan``), KinRT's experts under ``layers/moe_1/expert_<k>`` and its router under
``global_router_1``. LoRA factors are merged into the weights they adapt (alpha = rank: scale 1).
The math these weights run in is ``export/model.py``'s, checked against openpi's own outputs by
``tests/test_openpi_import.py``.

Reading Orbax needs JAX (``pip install 'kinrt-edge[jax]'``); nothing here is imported by the edge runtime.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import torch

from export.model import KinRTPolicy
from kinrt_edge.core.config import KinRTConfig
from kinrt_edge.core.contained_path import contained_path
from kinrt_edge.core.errors import ExportError
from kinrt_edge.core.transforms import NormStats

LLM, IMG = "PaliGemma/llm", "PaliGemma/img"
ENCODER = f"{IMG}/Transformer/encoderblock"


class OpenpiImportError(ExportError):  # an export refused: caught as ExportError by whoever exports
    """An openpi / KinRT checkpoint this importer cannot map, or not such a checkpoint at all."""


def is_openpi_checkpoint(path: str | Path) -> bool:
    """A step directory (``<step>/params/_METADATA``) or its ``params`` directory itself."""
    path = Path(path)
    return (path / "params" / "_METADATA").is_file() or ((path / "_METADATA").is_file() and path.name == "params")


def params_dir(path: str | Path) -> Path:
    path = Path(path)
    return path if path.name == "params" and (path / "_METADATA").is_file() else path / "params"


def read_params(path: str | Path) -> dict[str, np.ndarray]:
    """The checkpoint's leaves by path, Orbax's ``params`` item and trailing ``value`` stripped, in their stored dtype
    (bf16 as served: widened to float32 leaf by leaf as they are mapped, so a full-size tree is never held twice)."""
    try:
        import jax
        import orbax.checkpoint as ocp
    except ImportError:
        raise OpenpiImportError("reading an openpi / KinRT JAX checkpoint needs JAX and Orbax: pip install 'kinrt-edge[jax]'") from None
    where = params_dir(path)
    if not (where / "_METADATA").is_file():
        raise OpenpiImportError(f"{path}: no Orbax params tree (expected {where}/_METADATA); give the checkpoint's <step> directory")
    with ocp.PyTreeCheckpointer() as checkpointer:
        tree = checkpointer.metadata(where).tree
        restore = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree)
        restored = checkpointer.restore(where, ocp.args.PyTreeRestore(item=tree, restore_args=restore))
    leaves = {}
    for key_path, value in jax.tree_util.tree_flatten_with_path(restored)[0]:
        keys = [str(getattr(k, "key", getattr(k, "idx", k))) for k in key_path]
        if keys and keys[0] == "params":  # openpi saves {"params": state}
            keys = keys[1:]
        if keys and keys[-1] == "value":  # nnx.State leaves (restore_params strips them too)
            keys = keys[:-1]
        leaves["/".join(keys)] = np.asarray(value)
    del restored
    return merge_lora(leaves)


def merge_lora(leaves: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Fold LoRA factors into their weights: ``w + a @ b`` (openpi's alpha = rank, so the scale is 1)."""
    merged = dict(leaves)
    for name in [n for n in leaves if n.endswith("lora_a")]:
        a, b_name = leaves[name], name[: -len("lora_a")] + "lora_b"
        if b_name not in leaves:
            raise OpenpiImportError(f"LoRA factor {name} has no {b_name}")
        # einsum weights: <w>/lora_a beside <w>/w; FFN weights: <name>_lora_a beside <name>
        base = name[: -len("/lora_a")] + "/w" if name.endswith("/lora_a") else name[: -len("_lora_a")]
        if base not in leaves:
            raise OpenpiImportError(f"LoRA factor {name} adapts {base}, which the checkpoint does not have")
        delta = np.matmul(a.astype(np.float32), leaves[b_name].astype(np.float32))
        if delta.shape != leaves[base].shape:
            raise OpenpiImportError(f"LoRA {name} @ {b_name} has shape {delta.shape}, {base} has {leaves[base].shape}")
        merged[base] = leaves[base].astype(np.float32) + delta.astype(np.float32)
        del merged[name], merged[b_name]
    return merged


def infer_config(
    params: dict[str, np.ndarray],
    *,
    horizon: int = 50,
    max_tokens: int | None = None,
    control_hz: float = 20.0,
    action_mode: str = "absolute",
) -> KinRTConfig:
    """The model configuration the tree's shapes imply (what they cannot say: ``horizon``, ``max_tokens``, rate)."""
    need = lambda name: _leaf(params, name)  # noqa: E731
    pi0 = "action_time_mlp_in/kernel" in params  # pi0: state token and action-time MLP; pi0.5: time MLP for adaRMS
    if any(n.startswith(f"{LLM}/global_router_1/scale_adapter") for n in params):
        raise OpenpiImportError("this is a KinRT AdaMoE checkpoint (global_router_1/scale_adapter), which is not supported")
    patch = need(f"{IMG}/embedding/kernel")  # (p, p, 3, vit_width)
    tokens = need(f"{IMG}/pos_embedding").shape[1]
    side = int(round(tokens**0.5))
    if side * side != tokens:
        raise OpenpiImportError(f"{IMG}/pos_embedding holds {tokens} positions, not a square grid of patches")
    q = need(f"{LLM}/layers/attn/q_einsum/w")  # (depth, heads, width, head_dim)
    kv = need(f"{LLM}/layers/attn/kv_einsum/w")  # (depth, 2, kv_heads, width, head_dim)
    experts = sorted({int(m.group(1)) for n in params if (m := re.match(rf"{LLM}/layers/moe_1/expert_(\d+)/", n))})
    if experts != list(range(len(experts))):
        raise OpenpiImportError(f"expert indices {experts} are not 0..{len(experts) - 1}")
    router = {}
    if experts:
        hidden = need(f"{LLM}/global_router_1/context_proj/kernel").shape[1]
        router = dict(num_experts=len(experts), top_k=1, router_type="mlp", router_hidden=hidden)
    else:
        router = dict(num_experts=0)
    return KinRTConfig(
        image_size=side * patch.shape[0],
        patch_size=patch.shape[0],
        vit_width=patch.shape[3],
        vit_depth=need(f"{ENCODER}/LayerNorm_0/scale").shape[0],
        vit_heads=need(f"{ENCODER}/MultiHeadDotProductAttention_0/query/kernel").shape[2],
        vit_mlp_dim=need(f"{ENCODER}/MlpBlock_0/Dense_0/kernel").shape[2],
        width=q.shape[2],
        depth=q.shape[0],
        num_heads=q.shape[1],
        num_kv_heads=kv.shape[2],
        head_dim=q.shape[3],
        mlp_dim=need(f"{LLM}/layers/mlp/linear").shape[1],
        max_tokens=(48 if pi0 else 200) if max_tokens is None else max_tokens,  # openpi's max_token_len
        vocab_size=need(f"{LLM}/embedder/input_embedding").shape[0],
        expert_width=need(f"{LLM}/layers/attn/q_einsum_1/w").shape[2],
        expert_mlp_dim=need(f"{LLM}/layers/mlp_1/linear").shape[1],
        horizon=horizon,
        action_dim=need("action_in_proj/kernel").shape[0],
        state_mode="linear" if pi0 else "tokens",  # pi0.5 writes the discretized state into the prompt
        norm_mode="zscore" if pi0 else "quantile",  # openpi's defaults for each
        architecture="pi0" if pi0 else "pi05",
        action_mode=action_mode,  # a delta mask is a data transform of the training config, not in the weights
        control_hz=control_hz,
        **router,
    )


def load_policy(params: dict[str, np.ndarray], config: KinRTConfig, *, consume: bool = False) -> KinRTPolicy:
    """A KinRTPolicy holding the checkpoint's weights; refuses leaves it did not expect or did not find, and wrong shapes.
    ``consume``: drop each leaf from ``params`` once mapped, so a full-size bf16 tree and its float32 model are never
    both whole in memory (the export's way; the leaves left are the ones nothing took)."""
    names = set(params)
    mapped, used = _state_dict(params if consume else dict(params), config)
    return policy_from(mapped, sorted(names - used), config)


def policy_from(mapped: dict[str, torch.Tensor], unused: list[str], config: KinRTConfig) -> KinRTPolicy:
    """The model holding ``mapped``, if it is exactly the model's parameters in their shapes and nothing was left over
    (``unused``: checkpoint names no parameter took); else one OpenpiImportError naming what does not fit."""
    if unused:
        raise OpenpiImportError(f"{len(unused)} checkpoint leaves are not mapped onto the model: {', '.join(unused[:12])}")
    with torch.device("meta"):  # no init: the weights are the checkpoint's, taken as they are (assign=True)
        model = KinRTPolicy(config)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(mapped))
    if missing:
        raise OpenpiImportError(f"{len(missing)} model parameters have no checkpoint leaf: {', '.join(missing[:12])}")
    wrong = [f"{k} {tuple(v.shape)} (model {tuple(expected[k].shape)})" for k, v in mapped.items() if v.shape != expected[k].shape]
    if wrong:
        raise OpenpiImportError(f"shapes differ from the config inferred from the checkpoint: {'; '.join(wrong[:8])}")
    model.load_state_dict(mapped, strict=True, assign=True)
    return model.eval()


def read_norm_stats(step: str | Path, asset_id: str | None = None) -> tuple[str, NormStats, NormStats]:
    """``assets/<asset_id>/norm_stats.json`` next to the params: (asset id, state stats, action stats)."""
    assets = Path(step) / "assets"
    found = sorted(p.parent.name for p in assets.glob("*/norm_stats.json")) if assets.is_dir() else []
    if asset_id is None:
        if len(found) != 1:
            listed = ", ".join(found) or "none"
            raise OpenpiImportError(
                f"{assets}: need exactly one assets/<asset_id>/norm_stats.json (found: {listed}); name one with --asset-id"
            )
        asset_id = found[0]
    # the asset id names a folder under assets/: it (and any symlink in it) must stay inside the checkpoint
    path = contained_path(
        assets, f"{asset_id}/norm_stats.json", source=step, field="assets/<asset id>/norm_stats.json", error=OpenpiImportError
    )
    try:
        stats = json.loads(path.read_text())["norm_stats"]
        state, actions = (
            NormStats(**{k: np.asarray(stats[part][k], np.float32) for k in ("mean", "std", "q01", "q99")}) for part in ("state", "actions")
        )
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise OpenpiImportError(f"{path}: not an openpi norm_stats.json ({type(err).__name__}: {err})") from None
    return asset_id, state, actions


# --- the mapping -----------------------------------------------------------------------------------------


def _leaf(params: dict[str, np.ndarray], name: str) -> np.ndarray:
    if name not in params:
        raise OpenpiImportError(f"the checkpoint has no leaf {name}: not an openpi pi0.5 / KinRT params tree?")
    return params[name]


def _state_dict(params: dict[str, np.ndarray], cfg: KinRTConfig) -> tuple[dict[str, torch.Tensor], set[str]]:
    """Leaf by leaf (a scanned leaf feeds every layer, then is dropped from ``params``): the peak is the float32 model."""
    used: set[str] = set()
    out: dict[str, torch.Tensor] = {}

    def take(name: str) -> np.ndarray:
        value = _leaf(params, name)
        used.add(name)
        del params[name]
        return value

    def put(key: str, value: np.ndarray) -> None:
        out[key] = torch.from_numpy(np.ascontiguousarray(value, dtype=np.float32))

    def dense(key: str, name: str, bias: bool = True) -> None:  # flax Dense (in, out) -> torch Linear (out, in)
        put(f"{key}.weight", take(f"{name}/kernel").T)
        if bias:
            put(f"{key}.bias", take(f"{name}/bias"))

    def scanned(key: str, name: str, layout=lambda w: w) -> None:  # leading depth axis -> one parameter per layer
        for i, w in enumerate(take(name)):
            put(key.format(i=i), layout(w))

    # SigLIP: conv stem (HWIO -> OIHW), learned positions, scanned encoder blocks, final LayerNorm, head = projector
    put("vision.patch.weight", take(f"{IMG}/embedding/kernel").transpose(3, 2, 0, 1))
    put("vision.patch.bias", take(f"{IMG}/embedding/bias"))
    put("vision.positions", take(f"{IMG}/pos_embedding")[0])
    v = "vision.layers.{i}"
    for ln, name in (("ln1", "LayerNorm_0"), ("ln2", "LayerNorm_1")):
        scanned(f"{v}.{ln}.weight", f"{ENCODER}/{name}/scale")
        scanned(f"{v}.{ln}.bias", f"{ENCODER}/{name}/bias")
    # query/key/value (width, heads, hd) -> one fused (3 * width, width) projection, q then k then v
    attn = f"{ENCODER}/MultiHeadDotProductAttention_0"
    qkv = [take(f"{attn}/{p}/kernel") for p in ("query", "key", "value")]
    for i in range(cfg.vit_depth):
        put(v.format(i=i) + ".qkv.weight", np.concatenate([w[i].reshape(cfg.vit_width, -1).T for w in qkv]))
    qkv = [take(f"{attn}/{p}/bias") for p in ("query", "key", "value")]
    for i in range(cfg.vit_depth):
        put(v.format(i=i) + ".qkv.bias", np.concatenate([b[i].reshape(-1) for b in qkv]))
    del qkv
    scanned(f"{v}.out.weight", f"{attn}/out/kernel", lambda w: w.reshape(-1, cfg.vit_width).T)  # (heads, hd, width)
    scanned(f"{v}.out.bias", f"{attn}/out/bias")
    for fc, name in (("fc1", "Dense_0"), ("fc2", "Dense_1")):
        scanned(f"{v}.{fc}.weight", f"{ENCODER}/MlpBlock_0/{name}/kernel", lambda w: w.T)
        scanned(f"{v}.{fc}.bias", f"{ENCODER}/MlpBlock_0/{name}/bias")
    put("vision.post_ln.weight", take(f"{IMG}/Transformer/encoder_norm/scale"))
    put("vision.post_ln.bias", take(f"{IMG}/Transformer/encoder_norm/bias"))
    dense("projector", f"{IMG}/head")

    # Gemma: embedding, then the prefix stream (no suffix) and the action expert (suffix _1), scanned over depth
    put("embed.weight", take(f"{LLM}/embedder/input_embedding"))
    layers = f"{LLM}/layers"
    for stream, sfx in (("prefix_layers.{i}", ""), ("expert_layers.{i}", "_1")):
        scanned(f"{stream}.attn.q.weight", f"{layers}/attn/q_einsum{sfx}/w", lambda q: q.transpose(0, 2, 1).reshape(-1, q.shape[1]))
        kv = take(f"{layers}/attn/kv_einsum{sfx}/w")  # (depth, 2, kv_heads, width, hd)
        for i, (k, v_) in enumerate(kv):
            put(f"{stream.format(i=i)}.attn.k.weight", k.transpose(0, 2, 1).reshape(-1, k.shape[1]))
            put(f"{stream.format(i=i)}.attn.v.weight", v_.transpose(0, 2, 1).reshape(-1, v_.shape[1]))
        del kv
        scanned(f"{stream}.attn.o.weight", f"{layers}/attn/attn_vec_einsum{sfx}/w", lambda o: o.reshape(-1, o.shape[2]).T)
    p, e = "prefix_layers.{i}", "expert_layers.{i}"
    scanned(f"{p}.input_norm.weight", f"{layers}/pre_attention_norm/scale")
    scanned(f"{p}.post_attn_norm.weight", f"{layers}/pre_ffw_norm/scale")
    _geglu(take, put, f"{p}.mlp", f"{layers}/mlp")
    for norm, name in (("input_norm", "pre_attention_norm_1"), ("post_attn_norm", "pre_ffw_norm_1")):
        if cfg.architecture == "pi0":  # plain RMSNorm
            scanned(f"{e}.{norm}.weight", f"{layers}/{name}/scale")
            continue
        scanned(f"{e}.{norm}.dense.weight", f"{layers}/{name}/Dense_0/kernel", lambda w: w.T)
        scanned(f"{e}.{norm}.dense.bias", f"{layers}/{name}/Dense_0/bias")
    _geglu(take, put, f"{e}.ffn.shared", f"{layers}/mlp_1")
    for k in range(cfg.num_experts):
        _geglu(take, put, f"{e}.ffn.experts.{k}", f"{layers}/moe_1/expert_{k}")
    put("prefix_norm.weight", take(f"{LLM}/final_norm/scale"))
    if cfg.architecture == "pi0":
        put("expert_norm.weight", take(f"{LLM}/final_norm_1/scale"))
        time = ("state_proj", "action_time_mlp_in", "action_time_mlp_out")
    else:
        dense("expert_norm.dense", f"{LLM}/final_norm_1/Dense_0")
        time = ("time_mlp_in", "time_mlp_out")
    if cfg.num_experts:
        dense("router.net.0", f"{LLM}/global_router_1/context_proj")
        dense("router.net.1", f"{LLM}/global_router_1/router", bias=False)
    for name in ("action_in_proj", "action_out_proj", *time):
        dense(name, name)
    return out, used


def _geglu(take, put, key: str, name: str) -> None:
    """Gemma's scanned gating_einsum (depth, 2, width, hidden) = [gate, up]; linear (depth, hidden, width) = down."""
    for i, gating in enumerate(take(f"{name}/gating_einsum")):
        put(f"{key.format(i=i)}.gate.weight", gating[0].T)
        put(f"{key.format(i=i)}.up.weight", gating[1].T)
    for i, linear in enumerate(take(f"{name}/linear")):
        put(f"{key.format(i=i)}.down.weight", linear.T)
