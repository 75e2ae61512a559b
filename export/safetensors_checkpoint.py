"""openpi PyTorch and LeRobot pi0.5 / pi0 checkpoints (``model.safetensors``) read into this repository's KinRTPolicy.

    tensors, layout = read_safetensors(path)       # openpi: paligemma_with_expert.*, LeRobot: the same under "model."
    config = infer_config(tensors, variants)       # widths from the shapes, heads from openpi's variant names
    policy = load_policy(tensors, config)          # every tensor mapped, or OpenpiImportError naming them

Both are the PyTorch port of openpi's pi0.5 and pi0 (``src/openpi/models_pytorch``; LeRobot's ``policies/pi05``,
``policies/pi0``), with Hugging Face names: ``paligemma.model.vision_tower`` (SigLIP), ``multi_modal_projector``,
``language_model`` (the prefix stream; its embedding is stored once, as the tied ``paligemma.lm_head``),
``gemma_expert`` (the action expert: pi0.5's adaRMS norms as ``.dense``, pi0's plain RMSNorm ``.weight``). pi0 has
``state_proj`` and ``action_time_mlp_*`` where pi0.5 has ``time_mlp_*``. Linear weights are already (out, in). What the
shapes cannot say (heads and head_dim) comes from the variant names in ``config.json``, openpi's Gemma configs
(``models/gemma.py``).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from export.model import KinRTPolicy
from export.openpi_checkpoint import OpenpiImportError, policy_from
from kinrt_edge.core import json_fields as fields
from kinrt_edge.core.config import KinRTConfig
from kinrt_edge.core.contained_path import contained_path
from kinrt_edge.core.transforms import NormStats

PG = "paligemma_with_expert.paligemma"
VISION = f"{PG}.model.vision_tower.vision_model"
LANGUAGE = f"{PG}.model.language_model"
EXPERT = "paligemma_with_expert.gemma_expert.model"
UNUSED = ("paligemma_with_expert.gemma_expert.lm_head.weight",)  # the expert never reads tokens: an untrained init
PI0_ONLY = ("state_proj", "action_time_mlp_in", "action_time_mlp_out")  # pi0.5 has time_mlp_in/out instead
# LeRobot's normalization_mapping (STATE, ACTION) -> ours; openpi: z-score for pi0, quantiles for pi0.5
LEROBOT_NORM = {"MEAN_STD": "zscore", "QUANTILES": "quantile"}

# openpi's Gemma variants (models/gemma.py get_config): (width, depth, mlp_dim, heads, kv_heads, head_dim)
GEMMA_VARIANTS = {
    "dummy": (64, 4, 128, 8, 1, 16),
    "gemma_300m": (1024, 18, 4096, 8, 1, 256),
    "gemma_300m_lora": (1024, 18, 4096, 8, 1, 256),
    "gemma_2b": (2048, 18, 16_384, 8, 1, 256),
    "gemma_2b_lora": (2048, 18, 16_384, 8, 1, 256),
}
# safetensors dtypes that widen to the model's float32 without loss; any other (int8, float64, bool) is refused
WIDENED_EXACTLY = ("F32", "BF16", "F16")
SO400M = (1152, 27, 4304, 16)  # openpi's SigLIP So400m/14 (models/siglip.py): width, depth, mlp, heads


@dataclass(frozen=True)
class Layout:
    kind: str  # "openpi PyTorch" | "LeRobot"
    weights: Path
    config: dict  # config.json (openpi's converter writes one; LeRobot's pretrained_model has one)


def read_safetensors(path: str | Path) -> tuple[dict[str, np.ndarray], Layout]:
    """The tensors by openpi PyTorch name (LeRobot's ``model.`` prefix stripped), and where they came from."""
    from safetensors import SafetensorError, safe_open
    from safetensors.numpy import load_file

    path = Path(path)
    weights = path / "model.safetensors" if path.is_dir() else path
    config_file = weights.parent / "config.json"
    try:
        config = json.loads(config_file.read_text()) if config_file.is_file() else {}
    except (OSError, ValueError) as err:
        raise OpenpiImportError(f"cannot read {config_file}: {type(err).__name__}: {err}") from None
    fields.mapping(config, source=config_file, field="the whole file", error=OpenpiImportError)
    try:
        with safe_open(weights, "np") as f:  # the header only: a dtype the model does not have is refused, never cast
            wrong = {name: dtype for name in f.keys() if (dtype := f.get_slice(name).get_dtype()) not in WIDENED_EXACTLY}
        if wrong:
            listed = ", ".join(f"{name} ({dtype})" for name, dtype in sorted(wrong.items())[:8])
            raise OpenpiImportError(
                f"{weights}: {len(wrong)} tensors have a dtype the model does not have: {listed}; "
                f"expected {', '.join(WIDENED_EXACTLY)} (widened exactly to float32), never cast"
            )
        tensors = load_file(weights)
    except (OSError, ValueError, SafetensorError) as err:
        raise OpenpiImportError(f"cannot read {weights}: {type(err).__name__}: {err}") from None
    lerobot = config.get("type") in ("pi05", "pi0") or any(k.startswith("model.paligemma_with_expert.") for k in tensors)
    if lerobot:
        tensors = {k.removeprefix("model."): v for k, v in tensors.items()}
    for name in list(tensors):  # bf16 files (as served) widen exactly; one at a time, so the file is never held twice
        tensors[name] = np.asarray(tensors.pop(name), dtype=np.float32)
    return tensors, Layout("LeRobot" if lerobot else "openpi PyTorch", weights, config)


def infer_config(
    tensors: dict[str, np.ndarray],
    layout: Layout,
    *,
    max_tokens: int | None = None,
    vit_heads: int | None = None,
    action_mode: str = "absolute",
) -> KinRTConfig:
    """The model configuration: widths and depths from the shapes, heads from the variants ``config.json`` names.
    ``vit_heads``: the weights cannot say SigLIP's head count; openpi's So400m/14 has 16, any other tower must say its own."""
    need = lambda name: _tensor(tensors, name)  # noqa: E731
    pi0 = _architecture(tensors, layout) == "pi0"
    streams = {}
    for role, prefix in (("paligemma_variant", LANGUAGE), ("action_expert_variant", EXPERT)):
        variant = layout.config.get(role, "gemma_2b" if role == "paligemma_variant" else "gemma_300m")  # openpi's defaults
        fields.text(variant, source=_config_file(layout), field=role, choices=GEMMA_VARIANTS, error=OpenpiImportError)
        width, _, mlp, heads, kv_heads, head_dim = GEMMA_VARIANTS[variant]
        found = need(f"{prefix}.layers.0.mlp.down_proj.weight").shape[0], need(f"{prefix}.layers.0.mlp.up_proj.weight").shape[0]
        if found != (width, mlp):  # the depth is counted, not taken from the variant: a shallower model still maps layer by layer
            raise OpenpiImportError(
                f"{layout.weights}: config.json says {role} {variant!r} (width {width}, mlp {mlp}) but the weights "
                f"are {found[0]} wide, mlp {found[1]}"
            )
        streams[role] = (width, _depth(tensors, prefix), mlp, heads, kv_heads, head_dim)
    width, depth, mlp, heads, kv_heads, head_dim = streams["paligemma_variant"]
    expert_width, expert_depth, expert_mlp, *expert_heads = streams["action_expert_variant"]
    if expert_depth != depth or tuple(expert_heads) != (heads, kv_heads, head_dim):
        raise OpenpiImportError(f"{layout.weights}: the two streams must share depth and heads (joint attention)")
    patch = need(f"{VISION}.embeddings.patch_embedding.weight")  # (vit_width, 3, p, p)
    vision = (patch.shape[0], _depth(tensors, f"{VISION}.encoder"), need(f"{VISION}.encoder.layers.0.mlp.fc1.weight").shape[0])
    if vit_heads is None:
        if vision != SO400M[:3]:  # a wrong head count would compute silently wrong attention: refuse instead
            raise OpenpiImportError(
                f"{layout.weights}: the vision tower (width, depth, mlp {vision}) is not openpi's SigLIP So400m/14 {SO400M[:3]}, "
                "and its head count cannot be read from the weights: pass --vit-heads N"
            )
        vit_heads = SO400M[3]
    tokens = need(f"{VISION}.embeddings.position_embedding.weight").shape[0]
    side = int(round(tokens**0.5))
    horizon_field = "chunk_size" if "chunk_size" in layout.config else "action_horizon"
    horizon = config_int(layout, horizon_field, 50)  # a horizon of 2.5 is refused, never truncated to 2
    return KinRTConfig(
        image_size=side * patch.shape[2],
        patch_size=patch.shape[2],
        vit_width=vision[0],
        vit_depth=vision[1],
        vit_heads=vit_heads,
        vit_mlp_dim=vision[2],
        width=width,
        depth=depth,
        num_heads=heads,
        num_kv_heads=kv_heads,
        head_dim=head_dim,
        mlp_dim=mlp,
        max_tokens=max_tokens or config_int(layout, "tokenizer_max_length", 48 if pi0 else 200),  # openpi's max_token_len
        vocab_size=need(f"{PG}.lm_head.weight").shape[0],
        expert_width=expert_width,
        expert_mlp_dim=expert_mlp,
        num_experts=0,
        horizon=horizon,
        action_dim=need("action_in_proj.weight").shape[1],
        state_mode="linear" if pi0 else "tokens",  # pi0: one state_proj token of the state padded to action_dim
        norm_mode=_norm_mode(layout, "zscore" if pi0 else "quantile"),
        architecture="pi0" if pi0 else "pi05",
        action_mode=action_mode,  # a data transform of the training config: the weights cannot say it
    )


def load_policy(tensors: dict[str, np.ndarray], config: KinRTConfig) -> KinRTPolicy:
    """A KinRTPolicy holding these weights; refuses tensors it did not expect or did not find, and wrong shapes."""
    used: set[str] = set(UNUSED) & set(tensors)
    out: dict[str, torch.Tensor] = {}

    def take(name: str) -> np.ndarray:
        used.add(name)
        return _tensor(tensors, name)

    def put(key: str, value: np.ndarray) -> None:
        out[key] = torch.from_numpy(np.ascontiguousarray(value, dtype=np.float32))

    def linear(key: str, name: str, bias: bool = True) -> None:
        put(f"{key}.weight", take(f"{name}.weight"))
        if bias:
            put(f"{key}.bias", take(f"{name}.bias"))

    pi0 = config.architecture == "pi0"

    def expert_norm(key: str, name: str) -> None:  # pi0: plain RMSNorm (Gemma's 1 + w); pi0.5: adaRMS modulation
        if pi0:
            put(f"{key}.weight", take(f"{name}.weight"))
        else:
            linear(f"{key}.dense", f"{name}.dense")

    put("vision.patch.weight", take(f"{VISION}.embeddings.patch_embedding.weight"))
    put("vision.patch.bias", take(f"{VISION}.embeddings.patch_embedding.bias"))
    put("vision.positions", take(f"{VISION}.embeddings.position_embedding.weight"))
    for i in range(config.vit_depth):
        src, dst = f"{VISION}.encoder.layers.{i}", f"vision.layers.{i}"
        linear(f"{dst}.ln1", f"{src}.layer_norm1")
        linear(f"{dst}.ln2", f"{src}.layer_norm2")
        qkv = [f"{src}.self_attn.{p}_proj" for p in "qkv"]
        put(f"{dst}.qkv.weight", np.concatenate([take(f"{n}.weight") for n in qkv]))
        put(f"{dst}.qkv.bias", np.concatenate([take(f"{n}.bias") for n in qkv]))
        linear(f"{dst}.out", f"{src}.self_attn.out_proj")
        linear(f"{dst}.fc1", f"{src}.mlp.fc1")
        linear(f"{dst}.fc2", f"{src}.mlp.fc2")
    linear("vision.post_ln", f"{VISION}.post_layernorm")
    linear("projector", f"{PG}.model.multi_modal_projector.linear")
    put("embed.weight", take(f"{PG}.lm_head.weight"))  # tied: the prefix's token embedding
    for i in range(config.depth):
        for dst, src in ((f"prefix_layers.{i}", f"{LANGUAGE}.layers.{i}"), (f"expert_layers.{i}", f"{EXPERT}.layers.{i}")):
            for p in "qkvo":
                linear(f"{dst}.attn.{p}", f"{src}.self_attn.{p}_proj", bias=False)
        p, e = f"prefix_layers.{i}", f"{LANGUAGE}.layers.{i}"
        put(f"{p}.input_norm.weight", take(f"{e}.input_layernorm.weight"))  # Gemma's (1 + w) in both ports
        put(f"{p}.post_attn_norm.weight", take(f"{e}.post_attention_layernorm.weight"))
        for ours, theirs in (("gate", "gate_proj"), ("up", "up_proj"), ("down", "down_proj")):
            linear(f"{p}.mlp.{ours}", f"{e}.mlp.{theirs}", bias=False)
            linear(f"expert_layers.{i}.ffn.shared.{ours}", f"{EXPERT}.layers.{i}.mlp.{theirs}", bias=False)
        for ours, theirs in (("input_norm", "input_layernorm"), ("post_attn_norm", "post_attention_layernorm")):
            expert_norm(f"expert_layers.{i}.{ours}", f"{EXPERT}.layers.{i}.{theirs}")
    put("prefix_norm.weight", take(f"{LANGUAGE}.norm.weight"))
    expert_norm("expert_norm", f"{EXPERT}.norm")
    time = PI0_ONLY if pi0 else ("time_mlp_in", "time_mlp_out")
    for name in ("action_in_proj", "action_out_proj", *time):
        linear(name, name)

    return policy_from(out, sorted(set(tensors) - used), config)


def read_norm_stats(layout: Layout, asset_id: str | None = None) -> tuple[str, NormStats, NormStats]:
    """openpi PyTorch: ``assets/<asset_id>/norm_stats.json`` beside the weights (as openpi's converter copies it);
    LeRobot: the normalizer step's state file named in ``policy_preprocessor.json``."""
    folder = layout.weights.parent
    if layout.kind != "LeRobot":
        from export.openpi_checkpoint import read_norm_stats as openpi_stats

        return openpi_stats(folder, asset_id)
    pipeline = folder / "policy_preprocessor.json"
    try:
        document = json.loads(pipeline.read_text())
    except (OSError, ValueError) as err:
        raise OpenpiImportError(f"{pipeline}: no normalizer statistics found ({type(err).__name__}: {err})") from None
    steps = fields.mapping(document, source=pipeline, field="the whole file", error=OpenpiImportError).get("steps")
    if not isinstance(steps, list) or not all(isinstance(s, dict) for s in steps):
        raise OpenpiImportError(f"{pipeline}: steps is {str(steps)[:80]!r}; expected a list of processor steps (JSON objects)")
    normalizer = next((s for s in steps if s.get("registry_name") == "normalizer_processor"), None)
    if normalizer is None:
        raise OpenpiImportError(f"{pipeline}: no normalizer_processor step, so no normalizer statistics found")
    # the state file is named by the checkpoint: it must be a file of this folder, never one elsewhere on the machine
    state_file = contained_path(folder, normalizer.get("state_file"), source=pipeline, field="state_file", error=OpenpiImportError)
    try:
        from safetensors import SafetensorError
        from safetensors.numpy import load_file

        stats = load_file(state_file)
        parts = [
            NormStats(**{k: np.asarray(stats[f"{key}.{k}"], np.float32) for k in NormStats.FIELDS})
            for key in ("observation.state", "action")
        ]
    except (OSError, ValueError, KeyError, TypeError, SafetensorError) as err:
        raise OpenpiImportError(f"{state_file}: no normalizer statistics found ({type(err).__name__}: {err})") from None
    return "lerobot", parts[0], parts[1]


def _tensor(tensors: dict[str, np.ndarray], name: str) -> np.ndarray:
    if name not in tensors:
        raise OpenpiImportError(f"the checkpoint has no tensor {name}: not an openpi / LeRobot pi0.5 or pi0 model.safetensors?")
    return tensors[name]


def _architecture(tensors: dict[str, np.ndarray], layout: Layout) -> str:
    """pi0 or pi05, from the tensors (openpi's converter writes no type); LeRobot's ``type`` must agree with them."""
    found = "pi0" if any(f"{name}.weight" in tensors for name in PI0_ONLY) else "pi05"
    said = layout.config.get("type") if layout.kind == "LeRobot" else None
    if said in ("pi0", "pi05") and said != found:
        raise OpenpiImportError(
            f"{layout.weights}: config.json says type {said!r} but the tensors are {found}'s "
            f"({'state_proj, action_time_mlp_*' if found == 'pi0' else 'time_mlp_*, no state_proj'})"
        )
    return found


def _norm_mode(layout: Layout, default: str) -> str:
    """LeRobot says its normalization in config.json (pi0: MEAN_STD, pi0.5: QUANTILES by default); openpi's converter
    does not, so openpi's default for the architecture holds. State and actions must share one mode here."""
    mapping = layout.config.get("normalization_mapping") if layout.kind == "LeRobot" else None
    if mapping is None:
        return default
    fields.mapping(mapping, source=_config_file(layout), field="normalization_mapping", error=OpenpiImportError)
    if not mapping:
        return default
    state, action = mapping.get("STATE"), mapping.get("ACTION")
    if not isinstance(state, str) or state != action or state not in LEROBOT_NORM:
        raise OpenpiImportError(
            f"{_config_file(layout)}: normalization_mapping STATE {mapping.get('STATE')!r}, ACTION {mapping.get('ACTION')!r}: "
            f"this runtime normalizes state and actions alike, by {' or '.join(LEROBOT_NORM)}"
        )
    return LEROBOT_NORM[state]


def _config_file(layout: Layout) -> Path:
    return layout.weights.parent / "config.json"


def config_int(layout: Layout, field: str, default: int, maximum: int = 100_000) -> int:
    """An integer field of ``config.json`` (a count, a length): >= 1, never a bool, a float or a string."""
    value = layout.config.get(field, default)
    return fields.integer(value, source=_config_file(layout), field=field, maximum=maximum, error=OpenpiImportError)


def _depth(tensors: dict[str, np.ndarray], prefix: str) -> int:
    layers = {int(m.group(1)) for k in tensors if (m := re.match(rf"{re.escape(prefix)}\.layers\.(\d+)\.", k))}
    if not layers or layers != set(range(len(layers))):
        raise OpenpiImportError(f"layers under {prefix} are not numbered 0..n-1: {sorted(layers)[:8]}")
    return len(layers)
