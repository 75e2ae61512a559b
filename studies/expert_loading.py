"""What the merged expert graph (experts.onnx) saves and costs: peak RSS and chunk time, beside one session per expert.

    python -m studies expert_loading BUNDLE [--threads 2] [--rounds 20] [--json out.json]

Peak RSS of prefix + expert sessions loaded three ways, each in a fresh process (`probe load --experts`): one expert
graph; every expert graph, a session each; the merged graph. Then the chunk time of each expert, its own session
against the merged one on the same inputs, timed in turns (A, B, A, B, ...) so a busy machine slows both alike.
Targets: merged RSS / one expert's <= 1.25, merged chunk time / per-expert session's <= 1.05.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from kinrt_edge.bench.observations import observation
from kinrt_edge.bench.runner import probe_load
from kinrt_edge.bench.stats import summary
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.fsio import atomic_write
from kinrt_edge.core.graph_io import CACHE_INPUTS, LEGACY_EXPERT_INPUTS, PREFIX_OUTPUTS, expert_feed
from kinrt_edge.runtime.policy import Policy

LOADS = ("one", "separate", "all")  # probe --experts: one graph, every graph a session each, as the runtime loads them


def memory(bundle: Path, threads: int) -> dict:
    """{load: the probe's figures}, and the ratios to one expert."""
    probes = {load: probe_load("ort", bundle, threads, load, steps=10) for load in LOADS}
    if not probes["all"]["merged_session"]:
        raise ConfigError(f"{bundle} has no merged expert graph; add one with `kinrt-edge merge-experts {bundle}`")
    one = probes["one"]["peak_rss_mb"]
    return {"probes": probes, "over_one": {load: p["peak_rss_mb"] / one for load, p in probes.items()}}


def speed(bundle: Path, threads: int, rounds: int) -> dict:
    """Each expert's chunk (the expert graph's run) in its own session and in the merged one, in turns."""
    merged, separate = Policy.load(bundle, threads=threads), Policy.load(bundle, threads=threads, merged=False)
    m = separate.manifest
    o = observation(0, m.camera_names, separate.state_stats)
    out = dict(zip(PREFIX_OUTPUTS, separate.prefix.run(list(PREFIX_OUTPUTS), separate.prefix_inputs(o.images, o.prompt, o.state))))
    feed = expert_feed(separate.noise(o.seed), *(out[n] for n in CACHE_INPUTS))
    if m.rtc is None:  # exported before real-time chunking
        feed = {n: feed[n] for n in LEGACY_EXPERT_INPUTS}
    calls = {}
    for k in range(m.num_experts):
        calls[f"per-expert e{k}"] = lambda k=k: separate.run_expert(k, feed)
        calls[f"merged e{k}"] = lambda k=k: merged.run_expert(k, feed)
    for fn in calls.values():  # twice: ORT allocates a session's planned memory on its second run
        fn(), fn()
    times = {name: [] for name in calls}
    for _ in range(rounds):
        for name, fn in calls.items():
            t = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t) * 1e3)
    ms = {name: summary(v) for name, v in times.items()}
    ratios = [ms[f"merged e{k}"]["p50"] / ms[f"per-expert e{k}"]["p50"] for k in range(m.num_experts)]
    return {"ms": ms, "merged_over_per_expert": ratios, "mean_ratio": float(np.mean(ratios))}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundle", type=Path)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--json", type=Path, help="Also write the figures here (atomically).")
    args = parser.parse_args(argv)
    report = {"bundle": str(args.bundle), "threads": args.threads, "rounds": args.rounds}
    report["rss"] = memory(args.bundle, args.threads)
    report["speed"] = speed(args.bundle, args.threads, args.rounds)
    console = Console()
    table = Table(title=f"merged expert graph, {args.threads} thread(s)")
    for column in ("experts loaded", "peak RSS MB", "/ one expert"):
        table.add_column(column)
    for load, label in zip(LOADS, ("one expert graph", "all, a session per expert", "all, the merged graph")):
        table.add_row(label, f"{report['rss']['probes'][load]['peak_rss_mb']:.0f}", f"{report['rss']['over_one'][load]:.3f}")
    console.print(table)
    s = report["speed"]
    console.print(
        f"chunk time, merged / per-expert session (p50, {args.rounds} rounds): "
        + ", ".join(f"e{k} {r:.3f}" for k, r in enumerate(s["merged_over_per_expert"]))
        + f"; mean {s['mean_ratio']:.3f}"
    )
    if args.json:
        atomic_write(args.json, json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
