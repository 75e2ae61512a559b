"""Measurements that need a fresh process: cold start, peak RSS, the sgemm peak.

Run by the benchmark as subprocesses, so that one backend's memory or thread pool never
contaminates another's figure, and so BLAS threads can be fixed before numpy loads:

    python -m kinrt_edge.bench.probe load ort BUNDLE --threads 2 --experts all   (one | all | separate)
    python -m kinrt_edge.bench.probe load torch CKPT --threads 2 --steps 10
    python -m kinrt_edge.bench.probe sgemm --threads 2 --size 2048

Each prints one JSON object on its last stdout line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _status_mb(field: str) -> float:
    """One kB field of /proc/self/status, in MB (Linux)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"{field} not found in /proc/self/status (RSS needs Linux)")


def peak_rss_mb() -> float:
    """VmHWM: the process's peak resident set."""
    return _status_mb("VmHWM")


def current_rss_mb() -> float:
    return _status_mb("VmRSS")


def probe_load(backend: str, path: str, threads: int, experts: str, steps: int, spinning: bool = False) -> dict:
    """Import, load, first chunk, then every loaded expert twice (steady-state arenas); peak RSS."""
    t0 = time.perf_counter()
    from kinrt_edge.bench.observations import observation
    from kinrt_edge.plugins import training_side
    from kinrt_edge.runtime.policy import Policy

    torch_side = training_side("the torch backend") if backend == "torch" else None  # imports torch
    t1 = time.perf_counter()
    baseline = current_rss_mb()
    if torch_side is not None:
        policy = torch_side.torch_policy(path, steps=steps, threads=threads)
        cameras, stats, count = policy.cfg.camera_names, policy.ckpt.state_stats, max(policy.cfg.num_experts, 1)
    else:
        # all: as the runtime loads them (the merged graph when the bundle has one); separate: one session per expert graph
        subset = [0] if experts == "one" else None
        policy = Policy.load(path, threads=threads, experts=subset, spinning=spinning, merged=experts != "separate")
        cameras, stats, count = policy.manifest.camera_names, policy.state_stats, len(policy.loaded_experts)
    t2 = time.perf_counter()
    obs = observation(0, tuple(cameras), stats)
    policy.infer(obs.images, obs.prompt, obs.state, seed=obs.seed, expert=0)
    t3 = time.perf_counter()
    # Steady state: ONNX Runtime plans a session's memory pattern on its first run and allocates
    # it on the second, so every loaded expert (and the prefix) runs twice before the peak is read.
    for k in [0, *(k for k in range(1, count) for _ in range(2))]:
        policy.infer(obs.images, obs.prompt, obs.state, seed=obs.seed, expert=k)
    return {
        "import_ms": (t1 - t0) * 1e3,
        "load_ms": (t2 - t1) * 1e3,
        "first_chunk_ms": (t3 - t2) * 1e3,
        "cold_start_ms": (t3 - t1) * 1e3,
        "baseline_rss_mb": baseline,
        "peak_rss_mb": peak_rss_mb(),
        "experts_loaded": count,
        "merged_session": getattr(policy, "merged", None) is not None,
    }


def probe_sgemm(threads: int, size: int, repeats: int) -> dict:
    """Best-of-`repeats` single-precision square matmul through numpy's BLAS, `threads` threads."""
    if any(os.environ.get(k) != str(threads) for k in THREAD_ENV):
        raise RuntimeError(f"set {THREAD_ENV} to {threads} before starting this probe (BLAS reads them at import)")
    import numpy as np

    rng = np.random.default_rng(0)
    a, b = (rng.standard_normal((size, size), dtype=np.float32) for _ in range(2))
    a @ b  # warm-up: page in, spin up the BLAS threads
    best = min(_timed(lambda: a @ b) for _ in range(repeats))
    return {"gflops": 2 * size**3 / best / 1e9, "size": size, "threads": threads, "best_ms": best * 1e3, "blas": _blas_name(np)}


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _blas_name(np) -> str:
    try:
        info = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        return f"{info.get('name')} {info.get('version')}"
    except Exception:  # older numpy: no dict mode; the name is informative only
        return "unknown"


def _backend(name: str) -> str:
    if name != "torch" and not name.startswith("ort"):
        raise argparse.ArgumentTypeError(f"{name!r}: torch or an ort backend (ort, ort-METHOD)")
    return name


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m kinrt_edge.bench.probe")
    sub = parser.add_subparsers(dest="what", required=True)
    load = sub.add_parser("load")
    load.add_argument("backend", type=_backend, help="torch (PATH: a checkpoint) or ort, ort-int8, ort-METHOD (PATH: a bundle)")
    load.add_argument("path")
    load.add_argument("--threads", type=int, required=True)
    load.add_argument("--experts", choices=["one", "all", "separate"], default="all")
    load.add_argument("--steps", type=int, default=10)
    load.add_argument("--spinning", action="store_true")
    sgemm = sub.add_parser("sgemm")
    sgemm.add_argument("--threads", type=int, required=True)
    sgemm.add_argument("--size", type=int, default=2048)
    sgemm.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    if args.what == "load":
        result = probe_load(args.backend, args.path, args.threads, args.experts, args.steps, args.spinning)
    else:
        result = probe_sgemm(args.threads, args.size, args.repeats)
    print(json.dumps(result))


if __name__ == "__main__":
    sys.exit(main())
