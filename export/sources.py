"""What `kinrt-edge export SOURCE` was given, and that source as a Checkpoint.

    source = detect(path)                 # which kind of checkpoint, or one error saying what was found instead
    ckpt = load_source(source, ...)       # a Checkpoint: torch model, norm stats, joints, delta mask, tokenizer

Recognized today: this repository's ``ckpt.pt`` and an openpi / KinRT JAX checkpoint (an Orbax
``<step>`` directory: ``params/`` plus ``assets/<asset_id>/norm_stats.json``). An openpi PyTorch
``model.safetensors`` and a LeRobot ``pretrained_model`` folder are recognized and refused by name
until their importers exist, so nobody mistakes them for a broken file.
"""

from __future__ import annotations

import dataclasses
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
            return Source(SourceKind.OPENPI_PYTORCH, path)
        return Source(SourceKind.KINRT_EDGE, path)  # load_checkpoint says what is wrong with any other file
    if not path.exists():
        raise ExportError(f"{path} does not exist; give a ckpt.pt, an openpi checkpoint's <step> directory or a model folder")
    if is_openpi_checkpoint(path):
        return Source(SourceKind.OPENPI_JAX, path)
    if (path / "config.json").is_file() and (path / "model.safetensors").is_file():
        return Source(SourceKind.LEROBOT, path)
    if (path / "model.safetensors").is_file():
        return Source(SourceKind.OPENPI_PYTORCH, path / "model.safetensors")
    steps = sorted((p for p in path.iterdir() if p.is_dir() and p.name.isdigit() and is_openpi_checkpoint(p)), key=lambda p: int(p.name))
    hint = f"; its newest step is {steps[-1]}: export that" if steps else ""
    raise ExportError(
        f"{path} is not a checkpoint this export reads (no params/ tree, model.safetensors or config.json){hint}. "
        "Give a ckpt.pt, an openpi/KinRT <step> directory, or an openpi PyTorch / LeRobot model folder"
    )


def load_source(
    source: Source, *, asset_id: str | None = None, action_mode: str = "delta", horizon: int = 50, max_tokens: int = 200
) -> Checkpoint:
    """The source as a Checkpoint; ``action_mode``, ``horizon`` and ``max_tokens`` only for sources whose weights
    cannot say them (openpi: the delta mask is a data transform of the training config; KinRT's DIYRobot configs use it)."""
    if source.kind is SourceKind.KINRT_EDGE:
        return load_checkpoint(source.path)
    if source.kind is SourceKind.OPENPI_JAX:
        return _openpi_jax(source.path, asset_id, action_mode, horizon, max_tokens)
    raise ExportError(f"{source.path}: a {source.kind.value}; importing this kind is not supported yet (openpi JAX and ckpt.pt are)")


def _openpi_jax(path: Path, asset_id: str | None, action_mode: str, horizon: int, max_tokens: int) -> Checkpoint:
    from export.openpi_checkpoint import infer_config, load_policy, read_norm_stats, read_params

    if action_mode not in ("delta", "absolute"):
        raise ExportError(f"--action-mode must be delta or absolute, got {action_mode!r}")
    params = read_params(path)
    config = dataclasses.replace(infer_config(params, horizon=horizon, max_tokens=max_tokens), action_mode=action_mode)
    asset, state_stats, action_stats = read_norm_stats(path, asset_id)
    dims = state_stats.q01.shape[0]
    if dims != len(joints.JOINT_NAMES) or action_stats.q01.shape[0] != dims:
        raise ExportError(
            f"{path}/assets/{asset}/norm_stats.json covers {dims} state and {action_stats.q01.shape[0]} action dimensions; "
            f"this runtime drives the DIYRobot's {len(joints.JOINT_NAMES)} joints ({', '.join(joints.JOINT_NAMES)})"
        )
    if dims > config.action_dim:
        raise ExportError(f"the norm stats cover {dims} dimensions but the model acts in {config.action_dim}")
    delta_mask = joints.DELTA_MASK if action_mode == "delta" else (False,) * dims
    extra = {"source": {"kind": SourceKind.OPENPI_JAX.value, "path": str(path), "asset_id": asset, "action_mode": action_mode}}
    return Checkpoint(
        model=load_policy(params, config), state_stats=state_stats, action_stats=action_stats, delta_mask=delta_mask, extra=extra
    )
