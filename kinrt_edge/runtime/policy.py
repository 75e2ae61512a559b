"""The torch-free policy: a verified bundle run by ONNX Runtime.

    policy = Policy.load("bundle/")
    out = policy.infer(images={"base_0_rgb": img, ...}, prompt="pick box", state=q)
    out.actions   # (H, D) absolute joint targets, joint order of kinrt_edge.core.joints
    out.expert, out.router_probs, out.timings_ms

Every expert is ready at load time, not on first use: the robot loop then has no first-time
stall when the router picks a new expert, and a broken expert graph fails at start-up instead
of mid-episode. A bundle with a merged expert graph (`experts.onnx`) runs all experts from that
one session, which holds the weights they share once; otherwise, or when only some experts are
loaded, each expert graph gets its own session, each with its own copy of the shared weights
(`kinrt-edge bench` measures both: BENCHMARKS.md).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort

from kinrt_edge.core import transforms
from kinrt_edge.core.errors import BundleError, ConfigError, ObservationError
from kinrt_edge.core.graph_io import EXPERT_INDEX_INPUT, EXPERT_INPUTS, EXPERT_OUTPUTS, LEGACY_EXPERT_INPUTS, PREFIX_OUTPUTS, GraphSpec
from kinrt_edge.core.manifest import CONTRACT_KEY, Manifest
from kinrt_edge.runtime import kernel_forms
from kinrt_edge.runtime.bundle import load_bundle

ORT_DTYPES = {"tensor(float)": "float", "tensor(bool)": "bool", "tensor(int64)": "int64"}


@dataclass
class PolicyOutput:
    actions: np.ndarray  # (H, D) absolute joint targets
    normalized_actions: np.ndarray  # (H, D) raw graph output
    expert: int
    router_probs: np.ndarray  # (N,)
    timings_ms: dict[str, float] = field(default_factory=dict)


def stage_timings(clock: tuple[float, ...], steps: int) -> dict[str, float]:
    """Milliseconds per stage from the six clock readings around them: every backend reports the same stages."""
    t0, t1, t2, t3, t4, t5 = clock
    ms = lambda a, b: (b - a) * 1e3
    return {
        "preprocess": ms(t0, t1),
        "prefix": ms(t1, t2),
        "route": ms(t2, t3),
        "denoise": ms(t3, t4),
        "denoise_per_step": ms(t3, t4) / steps,
        "postprocess": ms(t4, t5),
        "total": ms(t0, t5),
    }


def session_options(threads: int | None, spinning: bool = False) -> ort.SessionOptions:
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    if threads:
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
    # Idle pool threads block instead of spinning: a robot computer shares its few cores with the
    # control loop, cameras and CAN, and a spinning thread burns the cycles they need (measured: BENCHMARKS.md).
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    return opts


# At most this expert width, the expert graph is dispatch-bound (~100 small kernels per Euler step), and a second
# intra-op thread costs more in hand-offs than it computes; at paper widths two threads are faster (BENCHMARKS.md).
DISPATCH_BOUND_EXPERT_WIDTH = 256


def expert_threads(expert_width: int, threads: int | None) -> int | None:
    """The expert sessions' intra-op threads: one for a dispatch-bound expert graph, else the prefix's."""
    return 1 if expert_width <= DISPATCH_BOUND_EXPERT_WIDTH else threads


def resolve_providers(providers: list[str] | None) -> list[str]:
    """CPU by default; CUDA/TensorRT when asked for and present in this onnxruntime build."""
    if not providers:
        return ["CPUExecutionProvider"]
    available = ort.get_available_providers()
    missing = [p for p in providers if p not in available]
    if missing:
        raise ConfigError(f"execution providers {missing} are not available in this onnxruntime (available: {available})")
    return list(dict.fromkeys([*providers, "CPUExecutionProvider"]))


def _check_io(session: ort.InferenceSession, spec: GraphSpec, path: Path) -> None:
    """The session's inputs/outputs must be exactly what the manifest says."""
    for kind, actual, wanted in (("inputs", session.get_inputs(), spec.inputs), ("outputs", session.get_outputs(), spec.outputs)):
        got = [(a.name, tuple(int(d) for d in a.shape), ORT_DTYPES.get(a.type, a.type)) for a in actual]
        want = [(t.name, t.shape, t.dtype) for t in wanted]
        if got != want:
            raise BundleError(f"{path}: graph {kind} {got} do not match the manifest {want}; the bundle was altered, re-export it")


def _check_contract(prefix: ort.InferenceSession, manifest: Manifest) -> None:
    """The manifest must describe what the graphs were exported for: the prefix graph carries the digest of it."""
    sealed = prefix.get_modelmeta().custom_metadata_map.get(CONTRACT_KEY)
    if sealed != manifest.contract_digest():
        raise BundleError(
            f"{manifest.root}: the manifest's config, names, statistics or tokenizer are not what its graphs were exported for "
            f"({'no contract digest in ' + manifest.prefix.file if sealed is None else 'digest mismatch'}: edited after export?); "
            "re-export the bundle"
        )


def _expert_subset(experts: Sequence[int] | None, count: int) -> set[int]:
    if experts is None:
        return set(range(count))
    bad = [k for k in experts if not 0 <= int(k) < count]
    if bad or not experts:
        raise ConfigError(f"experts={list(experts)}: choose a non-empty subset of 0..{count - 1}")
    return {int(k) for k in experts}


class Policy:
    def __init__(
        self,
        manifest: Manifest,
        threads: int | None = None,
        providers: list[str] | None = None,
        experts: Sequence[int] | None = None,
        spinning: bool = False,
        merged: bool = True,
        integer_form: str | None = None,
        integer_probe: dict | None = None,
    ):
        """``experts``: load only these (memory figures); ``merged``: run all experts from the bundle's merged graph
        when it has one and all are loaded (False: one session per expert graph, for comparison). A quantized
        bundle's integer products run in the form this CPU computes exactly and fastest (kernel_forms.py):
        ``integer_form`` forces one the probe found exact, ``integer_probe`` decides by a given probe result."""
        self.manifest = manifest
        self.integer_form = kernel_forms.pick(manifest.quantization, integer_form, integer_probe)  # None: fp32 or other methods
        self.transform = manifest.transform()
        self.providers = resolve_providers(providers)
        opts = session_options(threads, spinning)
        self.prefix = self._session(manifest.prefix, opts)
        _check_contract(self.prefix, manifest)
        loaded = _expert_subset(experts, manifest.num_experts)  # all by default; a subset for memory figures
        use_merged = merged and manifest.merged_experts is not None and len(loaded) == manifest.num_experts
        expert_opts = session_options(expert_threads(manifest.config.expert_width, threads), spinning)
        self.merged = self._session(manifest.merged_experts, expert_opts) if use_merged else None
        # per expert graph: its own session, or None (not loaded, or run by the merged session)
        self.experts = [self._session(g, expert_opts) if k in loaded and not use_merged else None for k, g in enumerate(manifest.experts)]
        self._rng = np.random.default_rng()

    @classmethod
    def load(
        cls,
        bundle_dir: str | Path,
        threads: int | None = None,
        providers: list[str] | None = None,
        verify: bool = True,
        experts: Sequence[int] | None = None,
        spinning: bool = False,
        merged: bool = True,
        integer_form: str | None = None,
        integer_probe: dict | None = None,
    ) -> Policy:
        manifest = load_bundle(bundle_dir, verify=verify)
        return cls(
            manifest,
            threads=threads,
            providers=providers,
            experts=experts,
            spinning=spinning,
            merged=merged,
            integer_form=integer_form,
            integer_probe=integer_probe,
        )

    @property
    def loaded_experts(self) -> list[int]:
        if self.merged is not None:
            return list(range(self.manifest.num_experts))
        return [k for k, s in enumerate(self.experts) if s is not None]

    def run_expert(self, expert: int, feed: dict[str, np.ndarray]) -> np.ndarray:
        """Expert ``expert``'s denoising on ``feed`` (the expert graphs' inputs by name): the normalized actions."""
        if not 0 <= expert < self.manifest.num_experts:  # the merged graph's If chain would return its placeholder
            raise ObservationError(f"expert {expert} does not exist; this bundle has {self.manifest.num_experts} expert graphs")
        if self.merged is not None:
            return self.merged.run(list(EXPERT_OUTPUTS), {**feed, EXPERT_INDEX_INPUT: np.asarray(expert, np.int64)})[0]
        session = self.experts[expert]
        if session is None:
            raise ConfigError(f"expert {expert} was not loaded (this Policy was loaded with experts={self.loaded_experts})")
        return session.run(list(EXPERT_OUTPUTS), feed)[0]

    @property
    def state_stats(self) -> transforms.NormStats:
        return self.transform.state_stats

    @property
    def action_stats(self) -> transforms.NormStats:
        return self.transform.action_stats

    def _session(self, spec: GraphSpec, opts: ort.SessionOptions) -> ort.InferenceSession:
        path = self.manifest.path(spec.file)
        model: str | bytes = str(path)
        if self.integer_form is not None and self.integer_form.form == kernel_forms.SIGNED:
            try:
                rewritten, changed = kernel_forms.signed_weights(path)
            except BundleError as err:
                raise BundleError(f"{path}: {err}; re-export the bundle") from None
            if changed:
                model = rewritten
                # a graph given as bytes finds its external data here (all of a bundle's graphs share its folder)
                opts.add_session_config_entry("session.model_external_initializers_file_folder_path", str(path.parent))
        try:
            session = ort.InferenceSession(model, opts, providers=self.providers)
        except Exception as err:  # ORT raises its own exception types for bad protobufs / external data
            raise BundleError(
                f"{path}: onnxruntime cannot load this graph ({str(err).splitlines()[0][:300]}); re-export the bundle"
            ) from None
        _check_io(session, spec, path)
        return session

    # ------------------------------------------------------------------ transforms
    def prefix_inputs(self, images: dict[str, np.ndarray], prompt: str, state: np.ndarray) -> dict[str, np.ndarray]:
        return self.transform.prefix_inputs(images, prompt, state)

    def noise(self, seed: int | None) -> np.ndarray:
        rng = self._rng if seed is None else np.random.default_rng(seed)
        return rng.standard_normal((self.manifest.horizon, self.manifest.action_dim)).astype(np.float32)

    @property
    def max_delay(self) -> int:
        """The most committed actions an inference takes (real-time chunking); 0 for bundles exported before it."""
        return 0 if self.manifest.rtc is None else int(self.manifest.rtc["max_delay"])

    def rtc_inputs(self, committed: np.ndarray | None, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Absolute targets (d, robot dim) committed to the robot -> the expert graphs' (action_prefix, delay): the
        model's normalized action space at this observation's state, padded to the horizon."""
        d = 0 if committed is None else len(committed)
        if not 0 <= d <= self.max_delay:
            what = (
                "takes no committed actions (exported before real-time chunking)"
                if self.manifest.rtc is None
                else f"takes at most {self.max_delay}"
            )
            raise ObservationError(f"{d} committed actions, but this bundle {what}; commit fewer (or re-export the bundle)")
        return self.transform.action_prefix(committed, state, self.manifest.horizon), np.asarray(d, np.int64)

    # ------------------------------------------------------------------ inference
    def infer(
        self,
        images: dict[str, np.ndarray],
        prompt: str,
        state: np.ndarray,
        seed: int | None = None,
        expert: int | None = None,
        committed: np.ndarray | None = None,
    ) -> PolicyOutput:
        """One action chunk. ``seed`` fixes the flow-matching noise; ``expert`` overrides the router (evaluation).
        ``committed`` (d, robot dim): absolute targets the robot will execute before this chunk takes over (real-time
        chunking); the chunk's first d actions are then these, and the rest continue them."""
        clock = time.perf_counter
        t0 = clock()
        state = transforms.check_state(state, self.manifest.robot_dim)
        feed = self.prefix_inputs(images, prompt, state)
        noise = self.noise(seed)
        action_prefix, delay = self.rtc_inputs(committed, state)
        t1 = clock()
        prefix_k, prefix_v, prefix_mask, probs, chosen = self.prefix.run(list(PREFIX_OUTPUTS), feed)
        t2 = clock()
        chosen = int(chosen) if expert is None else int(expert)
        t3 = clock()
        expert_feed = dict(zip(EXPERT_INPUTS, (noise, prefix_k, prefix_v, prefix_mask, action_prefix, delay)))
        if self.manifest.rtc is None:  # graphs exported before real-time chunking
            expert_feed = {name: expert_feed[name] for name in LEGACY_EXPERT_INPUTS}
        normalized = self.run_expert(chosen, expert_feed)
        t4 = clock()
        actions = self.transform.joint_targets(normalized, state)
        t5 = clock()
        timings = stage_timings((t0, t1, t2, t3, t4, t5), self.manifest.steps)
        return PolicyOutput(actions=actions, normalized_actions=normalized, expert=chosen, router_probs=probs, timings_ms=timings)
