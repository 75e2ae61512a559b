"""What `kinrt-edge export SOURCE` was given, and that source as a Checkpoint.

    source = detect(path)                 # which kind of checkpoint, or one error saying what was found instead
    ckpt = load_source(source, ...)       # a Checkpoint: torch model, norm stats, joints, delta mask, tokenizer

Recognized: this repository's ``ckpt.pt``; an openpi / KinRT JAX checkpoint (an Orbax ``<step>`` directory:
``params/`` plus ``assets/<asset_id>/norm_stats.json``); an openpi PyTorch checkpoint (``model.safetensors``, from
openpi's converter, with ``config.json`` and ``assets/`` beside it); a LeRobot pi0.5 or pi0 ``pretrained_model`` folder
(``config.json`` of ``type`` pi05 or pi0, ``model.safetensors``, the normalizer's statistics in ``policy_preprocessor.json``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

from export.checkpoint import Checkpoint, load_checkpoint
from kinrt_edge.core import joints
from kinrt_edge.core.errors import ExportError


class SourceKind(Enum):
    KINRT_EDGE = "kinrt-edge checkpoint (ckpt.pt)"
    OPENPI_JAX = "openpi / KinRT JAX checkpoint (Orbax params)"
    OPENPI_PYTORCH = "openpi PyTorch checkpoint (model.safetensors)"
    LEROBOT = "LeRobot pretrained_model (config.json + model.safetensors)"


@dataclass(frozen=True)
class Source:
    kind: SourceKind
    path: Path


def detect(path: str | Path) -> Source:
    from export.openpi_checkpoint import is_openpi_checkpoint

    path = Path(path)
    if path.is_file():
        if path.name.endswith(".safetensors"):
            return _safetensors(path)
        return Source(SourceKind.KINRT_EDGE, path)  # load_checkpoint says what is wrong with any other file
    if not path.exists():
        raise ExportError(f"{path} does not exist; give a ckpt.pt, an openpi checkpoint's <step> directory or a model folder")
    if is_openpi_checkpoint(path):
        return Source(SourceKind.OPENPI_JAX, path)
    if (path / "model.safetensors").is_file():
        return _safetensors(path / "model.safetensors")
    steps = sorted((p for p in path.iterdir() if p.is_dir() and p.name.isdigit() and is_openpi_checkpoint(p)), key=lambda p: int(p.name))
    hint = f"; its newest step is {steps[-1]}: export that" if steps else ""
    raise ExportError(
        f"{path} is not a checkpoint this export reads (no params/ tree, model.safetensors or config.json){hint}. "
        "Give a ckpt.pt, an openpi/KinRT <step> directory, or an openpi PyTorch / LeRobot model folder"
    )


def _safetensors(weights: Path) -> Source:
    """LeRobot's folder has its processor pipelines and a config.json with the policy type; openpi's converter writes neither."""
    folder = weights.parent
    lerobot = (folder / "policy_preprocessor.json").is_file() or _config_type(folder) in ("pi05", "pi0")
    return Source(SourceKind.LEROBOT if lerobot else SourceKind.OPENPI_PYTORCH, weights)


def _config_type(folder: Path) -> str | None:
    try:
        return json.loads((folder / "config.json").read_text()).get("type")
    except (OSError, ValueError, AttributeError):
        return None


def load_source(
    source: Source,
    *,
    asset_id: str | None = None,
    action_mode: str = "delta",
    horizon: int = 50,
    max_tokens: int | None = None,
    vit_heads: int | None = None,
) -> Checkpoint:
    """The source as a Checkpoint. What the weights cannot say: ``action_mode`` (openpi's delta mask is a data transform
    of the training config; KinRT's DIYRobot configs use it), ``horizon`` and ``max_tokens`` for an Orbax tree (openpi's
    pi0.5: 50, 200; a safetensors folder's config.json says them), ``vit_heads`` for a SigLIP other than So400m/14."""
    if source.kind is SourceKind.KINRT_EDGE:
        return load_checkpoint(source.path)
    if action_mode not in ("delta", "absolute"):
        raise ExportError(f"--action-mode must be delta or absolute, got {action_mode!r}")
    if source.kind is SourceKind.OPENPI_JAX:
        from export import openpi_checkpoint as jax_tree

        params = jax_tree.read_params(source.path)
        config = jax_tree.infer_config(params, horizon=horizon, max_tokens=max_tokens, action_mode=action_mode)
        model = jax_tree.load_policy(params, config, consume=True)
        del params
        asset, state_stats, action_stats = jax_tree.read_norm_stats(source.path, asset_id)
    else:
        from export import safetensors_checkpoint as torch_file

        tensors, layout = torch_file.read_safetensors(source.path)
        config = torch_file.infer_config(tensors, layout, max_tokens=max_tokens, vit_heads=vit_heads, action_mode=action_mode)
        model = torch_file.load_policy(tensors, config)
        asset, state_stats, action_stats = torch_file.read_norm_stats(layout, asset_id)
        # LeRobot pads the state to max_state_dim before writing it into pi0.5's prompt (pi0 reads it through state_proj)
        if layout.kind == "LeRobot" and config.state_mode == "tokens":
            ckpt = _checkpoint(source, model, asset, state_stats, action_stats, action_mode)
            ckpt.extra["source"]["prompt_state_dim"] = torch_file.config_int(layout, "max_state_dim", config.action_dim, maximum=256)
            return ckpt
    return _checkpoint(source, model, asset, state_stats, action_stats, action_mode)


def _checkpoint(source: Source, model, asset: str, state_stats, action_stats, action_mode: str) -> Checkpoint:
    """An imported model with its statistics, for this runtime's 14 joints (the model's own action_dim may be padded)."""
    path = source.path
    dims = state_stats.q01.shape[0]
    if dims != len(joints.JOINT_NAMES) or action_stats.q01.shape[0] != dims:
        raise ExportError(
            f"{path}: the norm stats ({asset}) cover {dims} state and {action_stats.q01.shape[0]} action dimensions; "
            f"this runtime drives the DIYRobot's {len(joints.JOINT_NAMES)} joints ({', '.join(joints.JOINT_NAMES)})"
        )
    if dims > model.cfg.action_dim:
        raise ExportError(f"the norm stats cover {dims} dimensions but the model acts in {model.cfg.action_dim}")
    delta_mask = joints.DELTA_MASK if action_mode == "delta" else (False,) * dims
    extra = {"source": {"kind": source.kind.value, "path": str(path), "asset_id": asset, "action_mode": action_mode}}
    return Checkpoint(model=model, state_stats=state_stats, action_stats=action_stats, delta_mask=delta_mask, extra=extra)


def describe(config) -> str:
    """What an imported model is, in one line, for the CLI."""
    c = config
    base = "pi0" if c.architecture == "pi0" else "pi0.5"
    kind = f"KinRT MoE on {base} ({c.num_experts} experts, top-{c.top_k}, {c.router_type} router)" if c.num_experts else f"dense {base}"
    return (
        f"{kind}: SigLIP {c.vit_width} wide x {c.vit_depth} (patch {c.patch_size}, {c.image_size} px), prefix {c.width} x {c.depth}, "
        f"expert {c.expert_width}, {c.num_heads} heads / {c.num_kv_heads} KV / head_dim {c.head_dim}, vocabulary {c.vocab_size}, "
        f"{c.action_dim} action dims, {c.max_tokens} prompt tokens"
    )
