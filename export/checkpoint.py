"""`ckpt.pt`: the training side's checkpoint, readable with ``torch.load(weights_only=True)``.

Only tensors, strings, numbers, lists and dicts: no pickled objects. Keys:
    format_version   int, CHECKPOINT_VERSION
    kind             "kinrt-checkpoint"
    config           KinRTConfig as a dict
    state_dict       parameter name -> tensor
    norm_stats       {"state": {mean,std,q01,q99}, "actions": {...}} (lists of D floats)
    tokenizer        kinrt_edge.core.tokenizer.Tokenizer.spec() (word list included)
    camera_names     list[str]
    joint_names      list[str]
    action_mode      "delta" | "absolute"; delta_mask: list[bool] (True = relative to the current state)
    extra            free-form training metadata (step, seed, losses)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from export.model import KinRTPolicy, init_weights
from kinrt_edge.core import joints, tokenizer
from kinrt_edge.core.config import KinRTConfig, preset
from kinrt_edge.core.errors import CheckpointError, KinRTError
from kinrt_edge.core.fsio import atomic_write
from kinrt_edge.core.tokenizer import Tokenizer
from kinrt_edge.core.transforms import NormStats, ObservationTransform

CHECKPOINT_VERSION = 1
KIND = "kinrt-checkpoint"


@dataclass
class Checkpoint:
    model: KinRTPolicy
    state_stats: NormStats
    action_stats: NormStats
    joint_names: tuple[str, ...] = joints.JOINT_NAMES
    delta_mask: tuple[bool, ...] = joints.DELTA_MASK
    extra: dict = field(default_factory=dict)
    tokenizer: Tokenizer = tokenizer.DEFAULT

    @property
    def config(self) -> KinRTConfig:
        return self.model.cfg

    def problems(self) -> list[str]:
        """What makes this checkpoint unfit to export: non-finite weights or statistics (each named)."""
        return weight_problems(self.model.state_dict()) + stats_problems(self.state_stats, self.action_stats, len(self.joint_names))

    def transform(self) -> ObservationTransform:
        """The observation/action transforms of this checkpoint: the ones its bundle's manifest will give the runtime."""
        return ObservationTransform.for_model(self.config, self.tokenizer, self.state_stats, self.action_stats, self.delta_mask)


WEIGHTS_HINT = (
    "a checkpoint holds finite weights of the model's dtype and shape (never cast): use an earlier checkpoint or fix and re-save this one"
)
STATS_HINT = "the normalization statistics must be finite: recompute them from the dataset (an empty dataset or NaN in it gives NaN)"


def weight_problems(state: dict, expected: dict | None = None) -> list[str]:
    """Each tensor of `state` that is not a finite tensor of the dtype and shape in `expected` (default: its own), named."""
    out = []
    for name, tensor in state.items():
        ref = tensor if expected is None else expected[name]
        if not isinstance(tensor, torch.Tensor):
            out.append(f"state-dict entry {name!r} is a {type(tensor).__name__}, not a tensor")
        elif tensor.dtype != ref.dtype:
            out.append(f"tensor {name!r} has dtype {_dtype(tensor)}, the model's is {_dtype(ref)}")
        elif tensor.shape != ref.shape:
            out.append(f"tensor {name!r} has shape {tuple(tensor.shape)}, the model's is {tuple(ref.shape)}")
        elif tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            bad = int((~torch.isfinite(tensor)).sum())
            out.append(f"tensor {name!r} holds NaN/inf ({bad} of {tensor.numel()} values)")
    return out


def stats_problems(state_stats: NormStats, action_stats: NormStats, dim: int) -> list[str]:
    return [f"norm_stats.{what}.{p}" for what, stats in (("state", state_stats), ("actions", action_stats)) for p in stats.problems(dim)]


def _dtype(t: torch.Tensor) -> str:
    return str(t.dtype).removeprefix("torch.")


def join_problems(problems: list[str]) -> str:
    """The first few problems, for a one-line error."""
    return "; ".join(problems[:3]) + (f" (and {len(problems) - 3} more)" if len(problems) > 3 else "")


def save_checkpoint(ckpt: Checkpoint, path: str | Path) -> None:
    """Write atomically: a crash mid-write never leaves a truncated ckpt.pt behind."""
    cfg = ckpt.config
    payload = {
        "format_version": CHECKPOINT_VERSION,
        "kind": KIND,
        "config": cfg.to_dict(),
        "state_dict": {k: v.detach().cpu().contiguous() for k, v in ckpt.model.state_dict().items()},
        "norm_stats": {"state": ckpt.state_stats.to_dict(), "actions": ckpt.action_stats.to_dict()},
        "tokenizer": ckpt.tokenizer.spec(),
        "camera_names": list(cfg.camera_names),
        "joint_names": list(ckpt.joint_names),
        "action_mode": cfg.action_mode,
        "delta_mask": [bool(b) for b in ckpt.delta_mask],
        "extra": ckpt.extra,
    }
    atomic_write(path, lambda f: torch.save(payload, f))


def load_checkpoint(path: str | Path) -> Checkpoint:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated file, foreign pickle, not a torch file at all
        first_line = (str(err).splitlines() or [""])[0]
        raise CheckpointError(f"cannot read checkpoint {path}: {err.__class__.__name__}: {first_line}") from None
    if not isinstance(payload, dict) or payload.get("kind") != KIND:
        raise CheckpointError(
            f"{path} is not a KinRT checkpoint (no kind={KIND!r}); make one with `kinrt-edge init-checkpoint` or `kinrt-edge train`"
        )
    if payload.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} has checkpoint format {payload.get('format_version')}, this kinrt-edge reads {CHECKPOINT_VERSION}")
    try:
        tok = Tokenizer.from_spec(payload.get("tokenizer"))
    except KinRTError as err:
        raise CheckpointError(f"{path}: {err}") from None
    try:
        cfg = KinRTConfig.from_dict(payload["config"])
    except KinRTError as err:
        raise CheckpointError(f"{path}: {err}") from None
    if cfg.vocab_size != tok.vocab_size:
        raise CheckpointError(f"{path}: config vocab_size {cfg.vocab_size} != tokenizer vocabulary {tok.vocab_size}")
    model = KinRTPolicy(cfg)
    state, expected = payload.get("state_dict"), model.state_dict()
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: state_dict is a {type(state).__name__}, not a dict of tensors; re-save it with save_checkpoint")
    missing, unexpected = [k for k in expected if k not in state], [k for k in state if k not in expected]
    if missing or unexpected:
        raise CheckpointError(f"{path}: state dict does not match its config (missing {missing[:3]}, unexpected {unexpected[:3]})")
    problems = weight_problems(state, expected)
    if problems:
        raise CheckpointError(f"{path}: {join_problems(problems)}; {WEIGHTS_HINT}")
    model.load_state_dict(state)
    model.eval()
    try:
        stats = payload["norm_stats"]
        state_stats, action_stats = NormStats.from_dict(stats["state"]), NormStats.from_dict(stats["actions"])
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: norm_stats is malformed ({err!r}); re-save the checkpoint with save_checkpoint") from None
    problems = stats_problems(state_stats, action_stats, len(payload["joint_names"]))
    if problems:
        raise CheckpointError(f"{path}: {join_problems(problems)}; {STATS_HINT}")
    return Checkpoint(
        model=model,
        state_stats=state_stats,
        action_stats=action_stats,
        joint_names=tuple(payload["joint_names"]),
        delta_mask=tuple(payload["delta_mask"]),
        extra=payload.get("extra", {}),
        tokenizer=tok,
    )


def random_checkpoint(preset_name: str, seed: int, layers: int | None = None, **overrides) -> Checkpoint:
    """A valid, randomly initialized checkpoint with plausible DIYRobot normalization stats."""
    try:
        cfg = preset(preset_name, layers=layers, **overrides)
    except KinRTError as err:
        raise CheckpointError(str(err)) from None
    model = KinRTPolicy(cfg)
    init_weights(model, seed)
    model.eval()
    D = cfg.action_dim
    arm = np.ones(D, dtype=bool)
    arm[list(joints.GRIPPER_INDICES)] = False
    # Joint positions of +-1.5 rad for arms, 0..0.04 m for the grippers; deltas of +-0.3 rad per chunk step.
    state = NormStats(
        mean=np.where(arm, 0.0, 0.02), std=np.where(arm, 0.6, 0.012), q01=np.where(arm, -1.5, 0.0), q99=np.where(arm, 1.5, 0.04)
    )
    if cfg.action_mode == "delta":
        actions = NormStats(
            mean=np.where(arm, 0.0, 0.02), std=np.where(arm, 0.1, 0.012), q01=np.where(arm, -0.3, 0.0), q99=np.where(arm, 0.3, 0.04)
        )
    else:
        actions = state
    as32 = lambda s: NormStats(*(np.asarray(v, dtype=np.float32) for v in (s.mean, s.std, s.q01, s.q99)))
    delta_mask = joints.DELTA_MASK if cfg.action_mode == "delta" else (False,) * D
    return Checkpoint(
        model=model, state_stats=as32(state), action_stats=as32(actions), delta_mask=delta_mask, extra={"seed": seed, "random_init": True}
    )
