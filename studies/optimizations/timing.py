"""What every study shares: interleaved timing, one observation's feeds, and ONNX Runtime sessions built to order."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import onnxruntime as ort

from kinrt_edge.bench import stats
from kinrt_edge.bench.observations import observation
from kinrt_edge.core.graph_io import CACHE_INPUTS, PREFIX_OUTPUTS, expert_feed
from kinrt_edge.runtime.policy import Policy, session_options

LEVELS = {
    "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}


def interleaved(variants: dict[str, Callable[[], object]], rounds: int) -> dict:
    """variants: name -> zero-argument callable. p50 ms of each, timed in turns, plus quotients vs the first.

    Timing in turns (A, B, A, B, ...) on the same inputs cancels most of what a busy machine does to one variant.
    """
    times: dict[str, list[float]] = {name: [] for name in variants}
    for fn in variants.values():  # warm-up: first runs allocate and pack
        fn()
    for _ in range(rounds):
        for name, fn in variants.items():
            t = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t) * 1e3)
    out = {name: stats.summary(v) for name, v in times.items()}
    base = next(iter(variants))
    return {"ms": out, "ratio_vs_" + base: {n: out[n]["p50"] / out[base]["p50"] for n in variants}}


class Inputs:
    """One observation through the fp32 prefix: the feeds every study uses, and the graphs it times."""

    def __init__(self, bundle: Path, threads: int):
        self.policy = Policy.load(bundle, threads=threads, merged=False)  # the studies time the expert graphs themselves
        m = self.policy.manifest
        o = observation(0, m.camera_names, self.policy.state_stats)
        self.obs = o
        self.prefix_feed = self.policy.prefix_inputs(o.images, o.prompt, o.state)
        prefix_out = dict(zip(PREFIX_OUTPUTS, self.policy.prefix.run(list(PREFIX_OUTPUTS), self.prefix_feed)))
        self.expert_feed = expert_feed(self.policy.noise(o.seed), *(prefix_out[name] for name in CACHE_INPUTS))
        self.prefix_path = m.path(m.prefix.file)
        self.expert_path = m.path(m.experts[0].file)  # expert 0 stands for all: the graphs differ only in weights

    def graphs(self) -> tuple[tuple[str, Path, dict], ...]:
        """(name, graph file, feed) of the prefix and of expert 0."""
        return ("prefix", self.prefix_path, self.prefix_feed), ("expert", self.expert_path, self.expert_feed)


def open_session(path: Path, threads: int, level: str = "all") -> ort.InferenceSession:
    """A CPU session with the runtime's options, at the graph optimization level given (a key of LEVELS)."""
    opts = session_options(threads)
    opts.graph_optimization_level = LEVELS[level]
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
