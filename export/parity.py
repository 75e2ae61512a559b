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

import gc
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from export.checkpoint import Checkpoint
from kinrt_edge.core.errors import ExportError
from kinrt_edge.core.graph_io import EXPERT_INPUTS, PREFIX_OUTPUTS

TASK_WORDS = ("handover pen", "pick box", "rotate screwdriver", "pull bottle", "press button")


def max_delay(cfg) -> int:
    """The most committed actions the expert graphs take: the trained maximum, else (inpainting) all but one."""
    return cfg.rtc_max_delay or cfg.horizon - 1


def rtc_spec(cfg) -> dict:
    """The manifest's `rtc` entry for graphs exported from a model with this config."""
    return {"method": "prefix_conditioning" if cfg.rtc_max_delay else "inpainting", "max_delay": max_delay(cfg)}


@dataclass
class ParitySample:
    graph_inputs: dict[str, np.ndarray]  # prefix graph inputs, unbatched
    noise: np.ndarray  # (H, D)
    action_prefix: np.ndarray  # (H, D) normalized committed actions (real-time chunking); only the first `delay` count
    delay: int  # 0: nothing committed, the graph must compute what it computed before RTC existed

    def expert_feed(self, k, v, mask) -> dict[str, np.ndarray]:
        return dict(zip(EXPERT_INPUTS, (self.noise, k, v, mask, self.action_prefix, np.asarray(self.delay, np.int64))))

    def torch_rtc(self) -> dict:
        """sample_actions' RTC arguments; none at delay 0, so that sample checks the graph against the plain Euler loop."""
        if self.delay == 0:
            return {}
        return dict(action_prefix=torch.from_numpy(self.action_prefix)[None], delay=torch.tensor([self.delay]))

    def torch_obs(self) -> dict:
        g = {k: torch.from_numpy(v)[None] for k, v in self.graph_inputs.items()}
        return dict(images=g["images"], image_masks=g["image_masks"], tokens=g["tokens"], token_mask=g["token_mask"], state=g.get("state"))


def parity_samples(ckpt: Checkpoint, n: int, seed: int) -> list[ParitySample]:
    """Seeded observations through the runtime's own transforms (so the parity check covers them too); the first
    commits no action, the others a seeded number up to the largest delay the graphs take."""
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
        noise = rng.standard_normal((cfg.horizon, cfg.action_dim)).astype(np.float32)
        committed = (0.5 * rng.standard_normal((cfg.horizon, cfg.action_dim))).astype(np.float32)
        delay = 0 if i == 0 else int(rng.integers(1, max_delay(cfg) + 1))
        samples.append(ParitySample(inputs, noise, committed, delay))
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


@dataclass
class _TorchReference:
    """What the torch policy computes for one sample: prefix outputs, each expert forced, and its own routing."""

    k: np.ndarray  # (L, Hkv, P, hd): the batch axis dropped, as the expert graphs take it
    v: np.ndarray
    mask: np.ndarray  # (P,)
    probs: np.ndarray
    forced: list[np.ndarray]  # per expert graph: (H, D)
    routed: np.ndarray  # (H, D), with the policy's own routing


def _torch_reference(model, s: ParitySample, steps: int, graphs: int) -> _TorchReference:
    obs, noise, rtc = s.torch_obs(), torch.from_numpy(s.noise)[None], s.torch_rtc()
    with torch.no_grad():
        k, v, mask, routing = model.prefix(**obs)  # once: a full-size prefix takes tens of seconds on a CPU
        denoise = lambda expert: model.denoise(k, v, mask, routing, noise, steps, force_expert=expert, **rtc)[0].numpy()  # noqa: E731
        forced = [denoise(e if model.cfg.num_experts else None) for e in range(graphs)]
        routed = denoise(None)
    probs = routing[1][0].numpy() if routing else np.ones(1, np.float32)
    return _TorchReference(k[:, 0].numpy(), v[:, 0].numpy(), mask[0].numpy(), probs, forced, routed)


def release(model: torch.nn.Module) -> None:
    """Free a torch model's weights, before ONNX Runtime loads the graphs of a full-size model, so the two are never
    in memory together. The model cannot run afterwards. Each parameter object is emptied in place: the traced
    programs still hold those objects (in reference cycles), so replacing the module's parameters would free nothing."""
    for tensor in [*model.parameters(), *model.buffers()]:
        tensor.data = torch.empty(0, dtype=tensor.dtype)
    gc.collect()


def check_parity(
    ckpt: Checkpoint, prefix_path: Path, expert_paths: list[Path], steps: int, samples: list[ParitySample], release_model: bool = False
) -> ParityReport:
    """Torch first (every reference computed, then the model freed when ``release_model``), then ONNX Runtime one
    session at a time: the peak is the larger of the torch model and the prefix graph, not their sum."""
    refs = [_torch_reference(ckpt.model, s, steps, len(expert_paths)) for s in samples]
    if release_model:
        release(ckpt.model)
    report = ParityReport(expert_max_abs_err=[0.0] * len(expert_paths), samples=len(samples))
    err = lambda a, b: float(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)).max())  # noqa: E731
    prefix, agree, prefix_outputs = _session(prefix_path), 0, []
    for i, (s, ref) in enumerate(zip(samples, refs)):
        ort_k, ort_v, ort_mask, ort_probs, ort_expert = prefix.run(list(PREFIX_OUTPUTS), s.graph_inputs)
        _require_finite("prefix", i, {"prefix_k": (ort_k, ref.k), "prefix_v": (ort_v, ref.v), "router_probs": (ort_probs, ref.probs)})
        pairs = [(ort_k, ref.k), (ort_v, ref.v), (ort_probs, ref.probs)]
        report.prefix_max_abs_err = _worst(report.prefix_max_abs_err, *(err(a, b) for a, b in pairs))
        report.prefix_max_rel_err = _worst(report.prefix_max_rel_err, *(err(a, b) / max(float(np.abs(b).max()), 1e-6) for a, b in pairs))
        agree += int(int(ort_expert) == int(ref.probs.argmax())) * int(bool((ort_mask == ref.mask).all()))
        prefix_outputs.append((ort_k, ort_v, ort_mask, int(ort_expert)))
    del prefix
    for e, path in enumerate(expert_paths):
        session = _session(path)
        for i, (s, ref, (ort_k, ort_v, ort_mask, ort_expert)) in enumerate(zip(samples, refs, prefix_outputs)):
            actions = session.run(None, s.expert_feed(ref.k, ref.v, ref.mask))[0]  # forced, from torch K/V
            _require_finite(f"expert graph {e}", i, {"actions": (actions, ref.forced[e])})
            report.expert_max_abs_err[e] = _worst(report.expert_max_abs_err[e], err(actions, ref.forced[e]))
            if ort_expert == e:  # end to end: ORT prefix -> the expert ORT chose -> actions, against torch's own routing
                actions = session.run(None, s.expert_feed(ort_k, ort_v, ort_mask))[0]
                _require_finite(f"end-to-end (ONNX Runtime prefix -> expert {e})", i, {"actions": (actions, ref.routed)})
                report.end_to_end_max_abs_err = _worst(report.end_to_end_max_abs_err, err(actions, ref.routed))
        del session
    report.router_agreement = agree / max(len(samples), 1)
    return report
