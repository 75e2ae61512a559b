"""Parity of an exported bundle against the torch policy it came from.

Inputs are seeded and realistic, made by the runtime's own transforms (random uint8 images
over the whole [-1, 1] range, real tokenized prompts with discretized states, one
observation with a camera missing, Gaussian noise): never all-zeros, which lets a wrong
graph look right. The torch side is the
training code path (`KinRTPolicy.sample_actions`, unfolded MoE, Euler loop), so the
check covers the FFN folding, the unrolled denoising and the constant folding at once.
Any NaN/inf output, on either side, fails the check naming the output: NaN would otherwise
read as zero error, and argmax(NaN) as router agreement.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from export.checkpoint import Checkpoint
from kinrt_edge.core.errors import ExportError
from kinrt_edge.core.graph_io import EXPERT_INPUTS, PREFIX_OUTPUTS

TASK_WORDS = ("handover pen", "pick box", "rotate screwdriver", "pull bottle", "press button")


@dataclass
class ParitySample:
    graph_inputs: dict[str, np.ndarray]  # prefix graph inputs, unbatched
    noise: np.ndarray  # (H, D)

    def torch_obs(self) -> dict:
        g = {k: torch.from_numpy(v)[None] for k, v in self.graph_inputs.items()}
        return dict(images=g["images"], image_masks=g["image_masks"], tokens=g["tokens"], token_mask=g["token_mask"], state=g.get("state"))


def parity_samples(ckpt: Checkpoint, n: int, seed: int) -> list[ParitySample]:
    """Seeded observations through the runtime's own transforms (so the parity check covers them too)."""
    cfg, transform = ckpt.config, ckpt.transform()
    rng = np.random.default_rng(seed)
    S = cfg.image_size
    samples = []
    for i in range(n):
        # a raw joint state anywhere in the data's range, from a normalized one in [-1, 1]
        state = ckpt.state_stats.unnormalize(rng.uniform(-1, 1, len(ckpt.joint_names)), cfg.norm_mode)
        images = {name: rng.integers(0, 256, (S, S, 3), dtype=np.uint8) for name in cfg.camera_names}
        if i == 1 and len(images) > 1:
            images.pop(cfg.camera_names[-1])  # a missing camera must be masked out, not averaged in
        inputs = transform.prefix_inputs(images, TASK_WORDS[i % len(TASK_WORDS)], state)
        samples.append(ParitySample(inputs, rng.standard_normal((cfg.horizon, cfg.action_dim)).astype(np.float32)))
    return samples


@dataclass
class ParityReport:
    prefix_max_abs_err: float = 0.0  # K/V and router probabilities (K/V can be large: see the relative figure)
    prefix_max_rel_err: float = 0.0  # max abs error / max |reference| per output
    expert_max_abs_err: list[float] = field(default_factory=list)
    end_to_end_max_abs_err: float = 0.0
    router_agreement: float = 1.0
    samples: int = 0

    def worst(self) -> float:
        """The figure held to the tolerance: normalized actions (absolute) and the prefix (relative); NaN if any is NaN."""
        return _worst(self.prefix_max_rel_err, self.end_to_end_max_abs_err, *self.expert_max_abs_err)

    def to_dict(self) -> dict:
        return {
            k: getattr(self, k)
            for k in (
                "prefix_max_abs_err",
                "prefix_max_rel_err",
                "expert_max_abs_err",
                "end_to_end_max_abs_err",
                "router_agreement",
                "samples",
            )
        }


def _worst(*values: float) -> float:
    """The largest value, NaN if any is NaN (Python's max(0.0, nan) is 0.0: a NaN error would read as none)."""
    return float(np.max(np.asarray(values, dtype=np.float64)))


def _require_finite(what: str, sample: int, outputs: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """NaN/inf in an output fails parity naming it: NaN differences compare as no error and argmax(NaN) is 0 on both sides."""
    for name, (ort_value, torch_value) in outputs.items():
        sides = [side for side, value in (("ONNX Runtime", ort_value), ("torch", torch_value)) if not np.isfinite(value).all()]
        if not sides:
            continue
        cause = (
            "the model itself computes NaN/inf on realistic inputs (weights that overflow float32, or a diverged training run): "
            "use an earlier checkpoint"
            if "torch" in sides
            else "the exported graph computes what torch does not: an export bug, please report it with the checkpoint"
        )
        raise ExportError(
            f"parity failed: {what} output {name!r} holds NaN/inf ({' and '.join(sides)}) on parity observation {sample}; {cause}"
        )


def _session(path: Path) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def check_parity(ckpt: Checkpoint, prefix_path: Path, expert_paths: list[Path], steps: int, samples: list[ParitySample]) -> ParityReport:
    model = ckpt.model
    num_routed = model.cfg.num_experts
    prefix = _session(prefix_path)
    experts = [_session(p) for p in expert_paths]
    report = ParityReport(expert_max_abs_err=[0.0] * len(experts), samples=len(samples))
    agree = 0
    err = lambda a, b: float(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)).max())
    for i, s in enumerate(samples):
        obs = s.torch_obs()
        with torch.no_grad():
            k, v, mask, routing = model.prefix(**obs)
        ort_k, ort_v, ort_mask, ort_probs, ort_expert = prefix.run(list(PREFIX_OUTPUTS), s.graph_inputs)
        torch_probs = routing[1][0].numpy() if routing else np.ones(1, np.float32)
        torch_expert = int(torch_probs.argmax())
        _require_finite(
            "prefix", i, {"prefix_k": (ort_k, k.numpy()), "prefix_v": (ort_v, v.numpy()), "router_probs": (ort_probs, torch_probs)}
        )
        pairs = [(ort_k, k[:, 0].numpy()), (ort_v, v[:, 0].numpy()), (ort_probs, torch_probs)]
        report.prefix_max_abs_err = _worst(report.prefix_max_abs_err, *(err(a, b) for a, b in pairs))
        report.prefix_max_rel_err = _worst(report.prefix_max_rel_err, *(err(a, b) / max(float(np.abs(b).max()), 1e-6) for a, b in pairs))
        agree += int(int(ort_expert) == torch_expert) * int(bool((ort_mask == mask[0].numpy()).all()))
        feed = dict(zip(EXPERT_INPUTS, (s.noise, k[:, 0].numpy(), v[:, 0].numpy(), mask[0].numpy())))
        noise = torch.from_numpy(s.noise)[None]
        for e, session in enumerate(experts):  # every expert forced, from the same torch K/V
            ref, _ = model.sample_actions(obs, noise, steps, force_expert=e if num_routed else None)
            actions = session.run(None, feed)[0]
            _require_finite(f"expert graph {e}", i, {"actions": (actions, ref.numpy())})
            report.expert_max_abs_err[e] = _worst(report.expert_max_abs_err[e], err(actions, ref[0]))
        # End to end: ORT prefix -> the expert ORT chose -> actions, against torch with its own routing.
        ref, _ = model.sample_actions(obs, noise, steps)
        e2e_feed = dict(zip(EXPERT_INPUTS, (s.noise, ort_k, ort_v, ort_mask)))
        actions = experts[int(ort_expert)].run(None, e2e_feed)[0]
        _require_finite(f"end-to-end (ONNX Runtime prefix -> expert {int(ort_expert)})", i, {"actions": (actions, ref.numpy())})
        report.end_to_end_max_abs_err = _worst(report.end_to_end_max_abs_err, err(actions, ref[0]))
    report.router_agreement = agree / max(len(samples), 1)
    return report
