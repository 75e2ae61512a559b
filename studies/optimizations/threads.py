"""How the intra-op thread pool is set up: idle threads spinning or blocking, and how many threads."""

from __future__ import annotations

from pathlib import Path

from kinrt_edge.bench.observations import observation
from kinrt_edge.runtime.policy import Policy
from studies.optimizations.timing import Inputs, interleaved, open_session


def study_spinning(bundle: Path, threads: int, rounds: int, **_) -> dict:
    """Policy.infer with idle pool threads blocking (the runtime's default) vs spinning.

    Returns what, ms {blocking, spinning}, ratio_vs_blocking.
    """
    variants = {}
    for spinning in (False, True):
        policy = Policy.load(bundle, threads=threads, spinning=spinning)
        o = observation(1, policy.manifest.camera_names, policy.state_stats)
        variants["spinning" if spinning else "blocking"] = lambda p=policy, o=o: p.infer(o.images, o.prompt, o.state, seed=0)
    return {"what": "Policy.infer end to end", **interleaved(variants, rounds)}


def study_threads(threads: int, rounds: int, inputs: Inputs, **_) -> dict:
    """N vs 1 intra-op threads, per graph.

    Returns {prefix, expert}: each ms {"N threads", "1 threads"}, ratio_vs_N threads.
    """
    out = {}
    for graph, path, feed in inputs.graphs():
        counts = sorted({threads, 1}, reverse=True)
        variants = {f"{n} threads": (lambda s=open_session(path, n), f=feed: s.run(None, f)) for n in counts}
        out[graph] = interleaved(variants, rounds)
    return out
