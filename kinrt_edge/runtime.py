"""The torch-free policy: a verified bundle run by ONNX Runtime.

    policy = Policy.load("bundle/")
    out = policy.infer(images={"base_0_rgb": img, ...}, prompt="pick box", state=q)
    out.actions   # (H, D) absolute joint targets, joint order of kinrt_edge.joints
    out.expert, out.router_probs, out.timings_ms

Every expert session is created at load time, not on first use: the robot loop then has no
first-time stall when the router picks a new expert, and a broken expert graph fails at
start-up instead of mid-episode. The cost is the memory of N expert graphs (measured by
`kinrt-edge bench`); their shared weights are stored once in the bundle.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort

from kinrt_edge import preprocess, tokenizer
from kinrt_edge.bundle import Manifest, load_bundle
from kinrt_edge.errors import BundleError, ConfigError, ObservationError
from kinrt_edge.normalize import NormStats

ORT_DTYPES = {"tensor(float)": "float", "tensor(bool)": "bool", "tensor(int64)": "int64"}


@dataclass
class PolicyOutput:
    actions: np.ndarray  # (H, D) absolute joint targets
    normalized_actions: np.ndarray  # (H, D) raw graph output
    expert: int
    router_probs: np.ndarray  # (N,)
    timings_ms: dict[str, float] = field(default_factory=dict)


def session_options(threads: int | None, spinning: bool = False) -> ort.SessionOptions:
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    if threads:
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
    # Idle pool threads block instead of spinning: a robot computer shares its few cores with the
    # control loop, cameras and CAN, and a spinning thread burns the cycles they need
    # (BENCHMARKS.md: blocking is 5-10 % faster on a busy 2-core machine, equal on a quiet one).
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    return opts


def resolve_providers(providers: list[str] | None) -> list[str]:
    """CPU by default; CUDA/TensorRT when asked for and present in this onnxruntime build."""
    if not providers:
        return ["CPUExecutionProvider"]
    available = ort.get_available_providers()
    missing = [p for p in providers if p not in available]
    if missing:
        raise ConfigError(f"execution providers {missing} are not available in this onnxruntime (available: {available})")
    return list(dict.fromkeys([*providers, "CPUExecutionProvider"]))


def _check_io(session: ort.InferenceSession, spec: dict, path: Path) -> None:
    """The session's inputs/outputs must be exactly what the manifest says."""
    for kind, actual in (("inputs", session.get_inputs()), ("outputs", session.get_outputs())):
        got = [(a.name, [int(d) for d in a.shape], ORT_DTYPES.get(a.type, a.type)) for a in actual]
        want = [(s["name"], s["shape"], s["dtype"]) for s in spec[kind]]
        if got != want:
            raise BundleError(f"{path}: graph {kind} {got} do not match the manifest {want}; the bundle was altered, re-export it")


def observation_feed(images: dict[str, np.ndarray], prompt: str, state: np.ndarray, *, camera_names: tuple[str, ...],
                     image_size: int, max_tokens: int, prompt_tokenizer: tokenizer.Tokenizer, state_stats: NormStats,
                     norm_mode: str, state_mode: str) -> dict[str, np.ndarray]:
    """Observation -> the prefix graph's inputs (unbatched): the one definition every backend uses."""
    image_tensor, image_masks = preprocess.images_to_tensor(images, tuple(camera_names), image_size)
    normalized_state = state_stats.normalize(state, norm_mode)
    tokens, token_mask = prompt_tokenizer.tokenize(prompt, max_tokens, normalized_state if state_mode == "tokens" else None)
    feed = {"images": image_tensor, "image_masks": image_masks, "tokens": tokens, "token_mask": token_mask}
    if state_mode == "linear":
        feed["state"] = normalized_state
    return feed


def _expert_subset(experts: Sequence[int] | None, count: int) -> set[int]:
    if experts is None:
        return set(range(count))
    bad = [k for k in experts if not 0 <= int(k) < count]
    if bad or not experts:
        raise ConfigError(f"experts={list(experts)}: choose a non-empty subset of 0..{count - 1}")
    return {int(k) for k in experts}


class Policy:
    def __init__(self, manifest: Manifest, threads: int | None = None, providers: list[str] | None = None,
                 experts: Sequence[int] | None = None, spinning: bool = False):
        self.manifest = manifest
        cfg = manifest.config
        self.norm_mode = cfg["norm_mode"]
        self.state_mode = cfg["state_mode"]
        self.state_stats = NormStats.from_dict(manifest.data["norm_stats"]["state"])
        self.action_stats = NormStats.from_dict(manifest.data["norm_stats"]["actions"])
        self.delta_mask = np.asarray(manifest.data["delta_mask"], dtype=bool)
        try:
            self.tokenizer = tokenizer.Tokenizer.from_spec(manifest.data["tokenizer"])
        except ObservationError as err:
            raise BundleError(f"{manifest.root}: {err}") from None
        self.providers = resolve_providers(providers)
        opts = session_options(threads, spinning)
        self.prefix = self._session(manifest.graphs["prefix"], opts)
        loaded = _expert_subset(experts, manifest.num_experts)  # all by default; a subset for memory figures
        self.experts = [self._session(g, opts) if k in loaded else None for k, g in enumerate(manifest.graphs["experts"])]
        self._rng = np.random.default_rng()

    @classmethod
    def load(cls, bundle_dir: str | Path, threads: int | None = None, providers: list[str] | None = None, verify: bool = True,
             experts: Sequence[int] | None = None, spinning: bool = False) -> "Policy":
        return cls(load_bundle(bundle_dir, verify=verify), threads=threads, providers=providers, experts=experts, spinning=spinning)

    @property
    def loaded_experts(self) -> list[int]:
        return [k for k, s in enumerate(self.experts) if s is not None]

    def _session(self, spec: dict, opts: ort.SessionOptions) -> ort.InferenceSession:
        path = self.manifest.path(spec["file"])
        try:
            session = ort.InferenceSession(str(path), opts, providers=self.providers)
        except Exception as err:  # ORT raises its own exception types for bad protobufs / external data
            raise BundleError(f"{path}: onnxruntime cannot load this graph ({str(err).splitlines()[0][:300]}); re-export the bundle") from None
        _check_io(session, spec, path)
        return session

    # ------------------------------------------------------------------ transforms
    def prefix_inputs(self, images: dict[str, np.ndarray], prompt: str, state: np.ndarray) -> dict[str, np.ndarray]:
        m = self.manifest
        return observation_feed(images, prompt, state, camera_names=m.camera_names, image_size=m.image_size,
                                max_tokens=m.max_tokens, prompt_tokenizer=self.tokenizer, state_stats=self.state_stats,
                                norm_mode=self.norm_mode, state_mode=self.state_mode)

    def noise(self, seed: int | None) -> np.ndarray:
        rng = self._rng if seed is None else np.random.default_rng(seed)
        return rng.standard_normal((self.manifest.horizon, self.manifest.action_dim)).astype(np.float32)

    # ------------------------------------------------------------------ inference
    def infer(self, images: dict[str, np.ndarray], prompt: str, state: np.ndarray, seed: int | None = None,
              expert: int | None = None) -> PolicyOutput:
        """One action chunk. ``seed`` fixes the flow-matching noise; ``expert`` overrides the router (evaluation)."""
        clock = time.perf_counter
        t0 = clock()
        state = preprocess.check_state(state, self.manifest.action_dim)
        feed = self.prefix_inputs(images, prompt, state)
        noise = self.noise(seed)
        t1 = clock()
        prefix_k, prefix_v, prefix_mask, probs, chosen = self.prefix.run(None, feed)
        t2 = clock()
        chosen = int(chosen) if expert is None else int(expert)
        if not 0 <= chosen < len(self.experts):
            raise ObservationError(f"expert {chosen} does not exist; this bundle has {len(self.experts)} expert graphs")
        session = self.experts[chosen]
        if session is None:
            raise ConfigError(f"expert {chosen} was not loaded (this Policy was loaded with experts={self.loaded_experts})")
        t3 = clock()
        normalized = session.run(None, {"noise": noise, "prefix_k": prefix_k, "prefix_v": prefix_v, "prefix_mask": prefix_mask})[0]
        t4 = clock()
        actions = preprocess.actions_to_joints(normalized, self.action_stats, self.norm_mode, self.delta_mask, state)
        t5 = clock()
        ms = lambda a, b: (b - a) * 1e3
        timings = {"preprocess": ms(t0, t1), "prefix": ms(t1, t2), "route": ms(t2, t3), "denoise": ms(t3, t4),
                   "denoise_per_step": ms(t3, t4) / self.manifest.steps, "postprocess": ms(t4, t5), "total": ms(t0, t5)}
        return PolicyOutput(actions=actions, normalized_actions=normalized, expert=chosen, router_probs=probs, timings_ms=timings)
