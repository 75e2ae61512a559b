"""The benchmark itself: every backend on the same observations, interleaved, after warm-up.

Order of work in one run:
  1. load every backend (ONNX Runtime here; torch once per thread policy, each in a worker process of its
     own, torch_variants.py) and refuse backends that are not the same model;
  2. sgemm peak (subprocess, BLAS threads fixed); cold start and peak RSS per backend, and of the
     bundle with one vs all experts (one subprocess each, so no figure contaminates another);
  3. warm up, then `iters` rounds in which each backend infers
     the same observation with the same noise seed; the order rotates every round so that no
     backend always runs right after another one's threads went idle;
     after each inference, the safety layer checks that backend's chunk (the "safety" stage: timed on
     its own, not part of the end-to-end figure, which stays the policy's latency);
  4. fidelity against the reference backend on those observations (plus extra untimed ones);
  5. sgemm peak again (the machine is shared: the better of the two is the peak).

torch is compared at its best: the report's "torch" backend (and every torch/... ratio) is the torch
policy with the lowest end-to-end p50 in this run; every policy's figures stand beside it in
`torch_policies`. On a shared machine the policies differ by up to 8x from run to run, and which one
wins changes with the load, so only the fastest of the same run makes a fair verdict.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinrt_edge.bench import fidelity, flops, stats
from kinrt_edge.bench.backend_sources import QUANTIZED
from kinrt_edge.bench.observations import observation
from kinrt_edge.bench.probe import THREAD_ENV
from kinrt_edge.bench.torch_variants import DESCRIBE, TORCH_POLICIES, TorchWorker, parse_policies, policy_env
from kinrt_edge.core.errors import ConfigError, KinRTError
from kinrt_edge.core.joints import NUM_JOINTS
from kinrt_edge.core.manifest import QUANTIZATIONS
from kinrt_edge.plugins import training_side
from kinrt_edge.runtime.policy import Policy
from kinrt_edge.safety import SafetyLayer

DEFAULT_BACKENDS = ("torch", "ort", "ort-int8")  # what a bench runs unless told otherwise (--backends picks among them)
# QUANTIZED's ort-METHOD: the fp32 bundle quantized by `export --quantize METHOD` (ort-int8 is int8's); `--quantize` adds them
BACKENDS = ("torch", "ort", *QUANTIZED)  # also the order of the ratios: slower-expected first
SCHEMA_VERSION = 2  # 2: torch is the fastest of several thread policies (torch_policies)
# Fidelity: each backend against the first present of these references (every quantized variant against fp32).
REFERENCES = {"torch": (), "ort": ("torch",), **{name: ("ort", "torch") for name in QUANTIZED}}


@dataclass
class BenchSpec:
    paths: dict[str, Path]  # backend name -> checkpoint (torch) or bundle folder (ort, ort-int8)
    threads: int = 2
    iters: int = 20
    warmup: int = 3
    fidelity_samples: int = 32
    seed: int = 0
    steps: int = 10  # the torch backend's Euler steps (bundles carry theirs)
    sgemm_size: int = 2048
    full_depth: tuple[int, int] | None = None  # (MoT layers, ViT layers) to extrapolate to
    probes: bool = True  # subprocess figures (cold start, RSS); tests may turn them off for speed
    spinning: bool = False  # idle pool threads spin (each library's default) or block (the runtime's default)
    omp_wait_policy: str = "default"  # what thread_wait_policy() returned (reported when torch is not timed)
    safety: bool = True  # time SafetyLayer.check on every timed chunk (the "safety" stage)
    torch_policies: tuple[str, ...] = TORCH_POLICIES  # torch_variants.py; each its own worker process


def thread_wait_policy(spinning: bool) -> str:
    """OMP_WAIT_POLICY of this process's own torch (the exports and int8 variants the bench makes): passive
    unless `spinning`, an OMP_WAIT_POLICY set by the user kept. The timed torch runs in worker processes with
    each policy's own environment (torch_variants.py), which this does not touch. Returns the policy in force.
    """
    if "torch" in sys.modules:  # too late: libgomp has read its environment
        return f"{os.environ.get('OMP_WAIT_POLICY', 'default')} (torch was loaded before the bench could set it)"
    if not spinning:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return os.environ.get("OMP_WAIT_POLICY", "default")


def parse_quantize(text: str | None) -> list[str]:
    """`--quantize int8-tokens,int8`: the backends (ort-METHOD) those methods add; ConfigError on an unknown method."""
    methods = [m.strip() for m in (text or "").split(",") if m.strip()]
    unknown = [m for m in methods if m not in QUANTIZATIONS]
    if unknown or (text is not None and not methods):
        raise ConfigError(f"--quantize: unknown method {', '.join(unknown) or repr(text)}; choose from {', '.join(QUANTIZATIONS)}")
    return [f"ort-{m}" for m in dict.fromkeys(methods)]


def parse_torch_policies(text: str | None) -> tuple[str, ...]:
    """`--torch-policies`: the torch thread policies to measure (default all, TORCH_POLICIES); ConfigError on a bad name."""
    return parse_policies(text)


def load_backend(name: str, path: Path, threads: int, steps: int, spinning: bool = False):
    if name == "torch":
        return training_side("the torch backend").torch_policy(path, steps=steps, threads=threads)
    return Policy.load(path, threads=threads, spinning=spinning)


def run(spec: BenchSpec, progress: Callable[[str], None] = lambda msg: None) -> dict:
    names = [n for n in BACKENDS if n in spec.paths]
    if not names:
        raise ConfigError(f"no backend to run; choose from {list(BACKENDS)}")
    if "torch" in names and not spec.torch_policies:
        raise ConfigError(f"the torch backend needs at least one thread policy; choose from {', '.join(TORCH_POLICIES)}")
    policies = {}  # timed name ("torch:passive", "ort", ...) -> policy
    try:
        for name in names:
            if name == "torch":
                for tp in spec.torch_policies:
                    progress(f"loading torch ({tp}, worker process)")
                    policies[f"torch:{tp}"] = TorchWorker(tp, spec.paths["torch"], spec.threads, spec.steps)
            else:
                progress(f"loading {name}")
                policies[name] = load_backend(name, spec.paths[name], spec.threads, spec.steps, spec.spinning)
        return _run(spec, names, policies, progress)
    finally:
        for policy in policies.values():
            if isinstance(policy, TorchWorker):
                policy.close()


@dataclass
class _Measured:
    """What one run measured, before the report is built from it."""

    cfg: dict
    steps: int
    load_average: tuple[float, ...]
    peaks: list[dict]  # sgemm runs, before and after
    probes: dict  # subprocess figures per backend (and "ort:one_expert")
    safety: SafetyLayer | None
    outputs: dict  # timed name -> the timed rounds' outputs
    timed: dict  # timed name -> latency figures
    best: str | None  # the fastest torch policy (None: torch not timed)
    fidelity: dict

    @property
    def peak(self) -> float:
        return max(p["gflops"] for p in self.peaks)


def _run(spec: BenchSpec, names: list[str], policies: dict, progress: Callable[[str], None]) -> dict:
    return _report(spec, names, policies, _measure(spec, names, policies, progress))


def _measure(spec: BenchSpec, names: list[str], policies: dict, progress: Callable[[str], None]) -> _Measured:
    """Every figure of the run, in the order of the module docstring; ``policies`` gains "torch": the fastest one."""
    cfg, steps, cameras, state_stats, action_stats = _common_model(policies)  # refuse to compare different models
    obs = lambda i: observation(i, cameras, state_stats, spec.seed)
    load_average = os.getloadavg()
    progress("sgemm peak")
    peaks = [sgemm_peak(spec.threads, spec.sgemm_size)]
    probes = _probes(spec, names, progress) if spec.probes else {}
    safety = safety_layer(cfg) if spec.safety else None
    progress(f"warm-up ({spec.warmup} rounds)")
    for i in range(spec.warmup):
        o = observation(i, cameras, state_stats, spec.seed + 1)  # not one of the timed observations
        for policy in policies.values():
            out = policy.infer(o.images, o.prompt, o.state, seed=o.seed)
            if safety is not None:  # builds the layer's IK solvers, which a first check would otherwise time
                timed_safety_check(safety, out.actions, o.state)
    e2e, stage_ms, outputs, rejected = timed_rounds(policies, obs, spec.iters, progress, safety)
    timed = {name: _timed_figures(spec, name, cfg, e2e[name], stage_ms[name], rejected[name] if safety else None) for name in policies}
    best = None
    if "torch" in names:  # the verdict's torch: the lowest end-to-end p50 of this run
        best = min(spec.torch_policies, key=lambda tp: timed[f"torch:{tp}"]["e2e_ms"]["p50"])
        for key in (outputs, timed, policies):
            key["torch"] = key[f"torch:{best}"]
    progress("fidelity")
    fidelity_figures = measure_fidelity(
        {n: policies[n] for n in names},  # torch: the fastest policy's worker
        {n: outputs[n] for n in names},
        obs,
        spec.iters,
        max(spec.fidelity_samples, spec.iters),
        action_stats,
    )
    progress("sgemm peak (again)")
    peaks.append(sgemm_peak(spec.threads, spec.sgemm_size))
    return _Measured(cfg, steps, load_average, peaks, probes, safety, outputs, timed, best, fidelity_figures)


def _probes(spec: BenchSpec, names: list[str], progress: Callable[[str], None]) -> dict:
    """Cold start and peak RSS of each backend, and of the bundle with one expert, each in a subprocess of its own."""
    probes = {}
    for name in names:
        progress(f"cold start and peak RSS of {name} (subprocess)")
        env, threads = None, spec.threads
        if name == "torch":  # cold start and memory hardly depend on the wait policy: the first policy's
            env, threads = policy_env(spec.torch_policies[0], spec.threads)
        probes[name] = probe_load(name, spec.paths[name], threads, "all", spec.steps, spec.spinning, env)
        if name == "torch":
            probes[name]["torch_policy"] = spec.torch_policies[0]
    if "ort" in names:
        probes["ort:one_expert"] = probe_load("ort", spec.paths["ort"], spec.threads, "one", spec.steps, spec.spinning)
    return probes


def _timed_figures(spec: BenchSpec, name: str, cfg: dict, e2e: list, stage_ms: dict, rejected) -> dict:
    """One timed backend's latency figures; the GFLOP/s (keys starting with _) are turned into shares of the peak later."""
    st = {stage: stats.summary(v) for stage, v in stage_ms.items() if stage != "total"}
    figures = {
        "path": str(spec.paths[name.split(":")[0]]),
        "e2e_ms": stats.summary(e2e),
        "stages": st,
        "_prefix_gflops": flops.prefix_flops(cfg) / (st["prefix"]["p50"] * 1e-3) / 1e9,
        "_step_gflops": flops.denoise_step_flops(cfg) / (st["denoise_per_step"]["p50"] * 1e-3) / 1e9,
    }
    if rejected is not None:
        figures["safety_rejected"] = rejected
    return figures


def _backend_entry(m: _Measured, name: str) -> dict:
    t = m.timed[name]
    entry = {k: v for k, v in t.items() if not k.startswith("_")}
    entry.update(
        prefix_gflops=t["_prefix_gflops"],
        prefix_fraction_of_peak=t["_prefix_gflops"] / m.peak,
        denoise_step_gflops=t["_step_gflops"],
        denoise_step_fraction_of_peak=t["_step_gflops"] / m.peak,
    )
    return entry


def _report(spec: BenchSpec, names: list[str], policies: dict, m: _Measured) -> dict:
    """The report (schema: kinrt_edge/bench/schema.py) from what was measured."""
    backends = {}
    for name in names:
        backends[name] = _backend_entry(m, name)
        if name == "torch":
            backends[name]["torch_policy"] = m.best
        if name in m.probes:
            probe = m.probes[name]
            backends[name].update(cold_start_ms=probe["cold_start_ms"], peak_rss_mb=probe["peak_rss_mb"], probe=probe)
    main = "ort" if "ort" in backends else names[0]
    report = {
        "schema_version": SCHEMA_VERSION,
        "machine": {**machine_info(), "load_average": list(m.load_average), "load_average_end": list(os.getloadavg())},
        "settings": _settings(spec, names, policies, m),
        "model": {
            "config": m.cfg,
            "flops": {
                "prefix": flops.prefix_flops(m.cfg),
                "denoise_step": flops.denoise_step_flops(m.cfg),
                "counted": "analytic: matrix products only (kinrt_edge/bench/flops.py)",
            },
        },
        "sgemm_peak_gflops": m.peak,
        "sgemm_runs": m.peaks,
        "backends": backends,
        "ratios": stats.backend_ratios(backends, list(BACKENDS)),
        "fidelity": m.fidelity,
        "prefix_fraction_of_peak": backends[main]["prefix_fraction_of_peak"],
        "denoise_step_fraction_of_peak": backends[main]["denoise_step_fraction_of_peak"],
        "per_layer": per_layer(backends, m.cfg),
    }
    if m.best is not None:
        entries = {tp: _backend_entry(m, f"torch:{tp}") for tp in spec.torch_policies}
        report["torch_policies"] = torch_policy_report(spec, m.best, policies, m.outputs, entries, backends)
    if "ort" in m.probes:
        one, every = m.probes["ort:one_expert"]["peak_rss_mb"], m.probes["ort"]["peak_rss_mb"]
        report["rss_mb"] = {
            "one_expert": one,
            "all_experts": every,
            "all_over_one": every / one,
            "baseline": m.probes["ort"]["baseline_rss_mb"],
        }
    if spec.full_depth:
        report["extrapolated"] = extrapolate(backends, m.cfg, *spec.full_depth)
    return report


def _settings(spec: BenchSpec, names: list[str], policies: dict, m: _Measured) -> dict:
    torch = policies["torch"].child if m.best else None  # the policy the reported torch figures ran under (each its own: torch_policies)
    return {
        "threads": spec.threads,
        "iters": spec.iters,
        "warmup": spec.warmup,
        "seed": spec.seed,
        "fidelity_samples": max(spec.fidelity_samples, spec.iters),
        "steps": m.steps,
        "backends": names,
        "omp_wait_policy": (torch["omp_wait_policy"] or "default") if torch else spec.omp_wait_policy,
        "ort_spinning": spec.spinning,
        "safety": SAFETY_START if m.safety is not None else "not timed",
        **({"torch": torch["torch"], "torch_threads": torch["torch_threads"]} if torch else {}),
    }


def torch_policy_report(spec: BenchSpec, best: str, policies: dict, outputs: dict, entries: dict, backends: dict) -> dict:
    """Every torch policy's figures and its own ratios to the edge backends, beside the fastest (`best`)."""
    variants = {}
    for tp, entry in entries.items():
        worker = policies[f"torch:{tp}"]
        env, threads = policy_env(tp, spec.threads, base={})
        others = {n: b for n, b in backends.items() if n != "torch"}
        ratios = stats.backend_ratios({"torch": entry, **others}, list(BACKENDS))
        # the same chunks as the fastest policy's (only the threads' summation order may differ)
        diff = max(
            float(np.abs(a.normalized_actions - b.normalized_actions).max()) for a, b in zip(outputs[f"torch:{tp}"], outputs["torch"])
        )
        variants[tp] = {
            "describe": DESCRIBE[tp],
            "env": env,
            "threads": threads,
            "child": worker.child,
            **entry,
            "ratios": {pair: r for pair, r in ratios.items() if pair.startswith("torch/")},
            "max_abs_diff_vs_best": diff,
        }
    return {
        "measured": list(spec.torch_policies),
        "best": best,
        "chosen_by": "lowest end-to-end p50 of this run; backends.torch and the torch/... ratios are this policy's",
        "variants": variants,
    }


def timed_rounds(policies: dict, obs, iters: int, progress, safety: SafetyLayer | None = None) -> tuple[dict, dict, dict, dict]:
    """`iters` rounds; in each, every backend infers observation i with its noise seed, in a rotating order,
    and (with ``safety``) the layer checks the chunk right after.

    Returns per backend: end-to-end ms (wall clock around infer), stage ms lists ("safety" among them,
    outside the end to end), the outputs, how many of its chunks the layer rejected.
    """
    names = list(policies)
    e2e = {n: [] for n in names}
    stage_ms = {n: {} for n in names}
    outputs = {n: [] for n in names}
    rejected = {n: 0 for n in names}
    for i in range(iters):
        progress(f"round {i + 1}/{iters}")
        o = obs(i)
        for name in names[i % len(names) :] + names[: i % len(names)]:  # no backend always follows the same one
            ms, out = timed_infer(policies[name], o)
            e2e[name].append(ms)
            for stage, ms in out.timings_ms.items():
                stage_ms[name].setdefault(stage, []).append(ms)
            outputs[name].append(out)
            if safety is not None:
                ms, was_rejected = timed_safety_check(safety, out.actions, o.state)
                stage_ms[name].setdefault("safety", []).append(ms)
                rejected[name] += int(was_rejected)
    return e2e, stage_ms, outputs, rejected


def timed_infer(policy, o) -> tuple[float, object]:
    """(wall ms around infer, output); a worker process times its own infer, so the pipe is not in the figure."""
    if isinstance(policy, TorchWorker):
        return policy.timed_infer(o.images, o.prompt, o.state, seed=o.seed)
    t = time.perf_counter()
    out = policy.infer(o.images, o.prompt, o.state, seed=o.seed)
    return (time.perf_counter() - t) * 1e3, out


SAFETY_START = "each chunk checked from the observation's state clipped into the margined joint limits, at rest"


def safety_layer(cfg: dict) -> SafetyLayer | None:
    """The layer `run --sim`/`run --robot` would put behind this model; None for a model that does not
    command this robot's joints (the check needs (H, 14) targets)."""
    if cfg.get("action_dim") != NUM_JOINTS:
        return None
    return SafetyLayer(control_hz=float(cfg["control_hz"]))


def timed_safety_check(layer: SafetyLayer, actions: np.ndarray, state: np.ndarray) -> tuple[float, bool]:
    """(wall ms, rejected) of one check, as the executor's first chunk of an episode: from the measured
    state, at rest. The state is clipped into the limits so that a synthetic one (random stats) is not a
    0.2 ms rejection of the start but a full check of the chunk."""
    start = np.clip(np.asarray(state, dtype=np.float64), layer.lower, layer.upper)
    quiet = logging.getLogger("kinrt_edge.safety")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # a rejection logs a warning: counted in the report, not printed per chunk
    try:
        t = time.perf_counter()
        result = layer.check(actions, start, np.zeros(NUM_JOINTS))
        ms = (time.perf_counter() - t) * 1e3
    finally:
        quiet.setLevel(level)
    return ms, result.rejected


def _common_model(policies: dict) -> tuple:
    """Config, steps and the transforms' inputs all backends share; refuse to compare different models."""
    described = {}
    for name, p in policies.items():
        if isinstance(p, TorchWorker):
            described[name] = (p.cfg, p.steps, tuple(p.camera_names), p.state_stats, p.action_stats)
        elif name == "torch":  # an in-process TorchPolicy (load_backend)
            cfg, steps = p.cfg.to_dict(), p.steps
            described[name] = (cfg, steps, tuple(p.cfg.camera_names), p.ckpt.state_stats, p.ckpt.action_stats)
        else:
            cfg, steps = p.manifest.config.to_dict(), p.manifest.steps
            described[name] = (cfg, steps, p.manifest.camera_names, p.state_stats, p.action_stats)
    first_name, first = next(iter(described.items()))
    for name, d in described.items():
        if d[0] != first[0] or d[1] != first[1]:
            diff = sorted(k for k in set(d[0]) | set(first[0]) if d[0].get(k) != first[0].get(k))
            raise ConfigError(
                f"{name} and {first_name} are not the same model (config differs in {diff or 'steps'}; "
                f"steps {d[1]} vs {first[1]}): benchmark a checkpoint with the bundle exported from it"
            )
    return first


def measure_fidelity(policies: dict, outputs: dict, obs, timed: int, total: int, action_stats) -> dict:
    """Each backend against its reference (REFERENCES) on the timed observations plus extra untimed ones."""
    for i in range(timed, total):
        o = obs(i)
        for name, policy in policies.items():
            outputs[name].append(policy.infer(o.images, o.prompt, o.state, seed=o.seed))
    result = {}
    for name, policy in policies.items():
        ref = next((r for r in REFERENCES[name] if r in policies), None)
        if ref is not None:
            result[name] = {"reference": ref, **fidelity.compare(policy, outputs[name], outputs[ref], obs, action_stats)}
    return result


def per_layer(backends: dict, cfg: dict) -> dict:
    """Stage time / layer count (with `--layers L` each prefix 'layer' is one ViT plus one prefix layer)."""
    L = cfg["depth"]
    return {
        name: {"prefix_ms": b["stages"]["prefix"]["p50"] / L, "denoise_step_ms": b["stages"]["denoise_per_step"]["p50"] / L}
        for name, b in backends.items()
    }


def extrapolate(backends: dict, cfg: dict, depth: int, vit_depth: int) -> dict:
    """Full-depth latency ESTIMATED by scaling prefix and denoise time with their FLOPs (other stages kept)."""
    full = {**cfg, "depth": depth, "vit_depth": vit_depth}
    scale_prefix = flops.prefix_flops(full) / flops.prefix_flops(cfg)
    scale_step = flops.denoise_step_flops(full) / flops.denoise_step_flops(cfg)
    out = {
        "depth": depth,
        "vit_depth": vit_depth,
        "method": "p50 stage times scaled by the FLOP ratio of the full-depth graphs (an extrapolation, not a measurement)",
        "prefix_flop_scale": scale_prefix,
        "denoise_flop_scale": scale_step,
        "backends": {},
    }
    for name, b in backends.items():
        st = {k: v["p50"] for k, v in b["stages"].items()}
        prefix, denoise = st["prefix"] * scale_prefix, st["denoise"] * scale_step
        # "safety" is outside the measured end to end too (and does not grow with the model)
        rest = sum(v for k, v in st.items() if k not in ("prefix", "denoise", "denoise_per_step", "safety"))
        out["backends"][name] = {"prefix_ms": prefix, "denoise_ms": denoise, "e2e_ms": prefix + denoise + rest}
    return out


def sgemm_peak(threads: int, size: int) -> dict:
    env = {**os.environ, **{k: str(threads) for k in THREAD_ENV}}
    return _probe(["sgemm", "--threads", str(threads), "--size", str(size)], env)


def probe_load(backend: str, path: Path, threads: int, experts: str, steps: int, spinning: bool = False, env: dict | None = None) -> dict:
    args = ["load", backend, str(path), "--threads", str(threads), "--experts", experts, "--steps", str(steps)]
    return _probe(args + (["--spinning"] if spinning else []), dict(os.environ) if env is None else env)


def _probe(args: list[str], env: dict) -> dict:
    cmd = [sys.executable, "-m", "kinrt_edge.bench.probe", *args]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if result.returncode != 0:
        tail = (result.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise KinRTError(f"benchmark probe `{' '.join(args[:2])}` failed: {tail}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def machine_info() -> dict:
    import datetime as dt
    import platform
    from dataclasses import asdict

    import onnxruntime

    from kinrt_edge.runtime import kernel_forms

    model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            model = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {
        "cpu": model,
        "logical_cpus": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "onnxruntime": onnxruntime.__version__,
        "numpy": np.__version__,
        "load_average": list(os.getloadavg()),
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        # the form int8-tokens bundles run in on this CPU, and why (the probe, cached; runtime/kernel_forms.py)
        "integer_form": asdict(kernel_forms.pick(kernel_forms.METHODS[0])),
    }
