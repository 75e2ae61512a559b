"""What real-time chunking costs inside the expert graph: one expert's denoising, side by side, per bundle and delay.

    python -m studies rtc_graphs PLAIN RTC [LEGACY] [--delays 0,10] [--iters 200] [--threads 1]

Every bundle's expert 0 is run on the same prefix K/V (computed once by the first bundle's prefix graph: the
bundles must share widths), in an order shuffled each round so drift on a shared machine hits all of them alike.
PLAIN: a model trained without RTC (its graphs inpaint); RTC: one trained with prefix conditioning; LEGACY: a bundle
from before real-time chunking (no committed-action inputs), the graph as it was. p50 ratios against PLAIN at d = 0.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from kinrt_edge.bench.stats import summary
from kinrt_edge.core.graph_io import EXPERT_OUTPUTS, LEGACY_EXPERT_INPUTS, PREFIX_OUTPUTS, expert_feed
from kinrt_edge.runtime.policy import Policy


def prefix_cache(policy: Policy, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One observation's prefix K/V and mask, as the robot would compute them once per chunk."""
    m = policy.manifest
    images = {c: rng.integers(0, 256, (m.image_size, m.image_size, 3), dtype=np.uint8) for c in m.camera_names}
    state = policy.state_stats.unnormalize(rng.uniform(-0.8, 0.8, m.robot_dim), m.config.norm_mode)
    feed = policy.prefix_inputs(images, "pick up the box", state)
    k, v, mask, _, _ = policy.prefix.run(list(PREFIX_OUTPUTS), feed)
    return k, v, mask


def variants(bundles: dict[str, Policy], delays: list[int]) -> list[tuple[str, Policy, int]]:
    """(label, policy, delay) for each bundle at each delay it takes; a legacy bundle only at d = 0."""
    out = []
    for name, policy in bundles.items():
        for d in delays if policy.max_delay else [0]:
            if d <= policy.max_delay:
                out.append((f"{name} d={d}", policy, d))
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("plain", type=Path)
    parser.add_argument("rtc", type=Path)
    parser.add_argument("legacy", type=Path, nargs="?")
    parser.add_argument("--delays", default="0,10")
    parser.add_argument("--iters", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    paths = {"plain": args.plain, "rtc": args.rtc} | ({"legacy": args.legacy} if args.legacy else {})
    bundles = {name: Policy.load(path, threads=args.threads, experts=[0]) for name, path in paths.items()}
    rng = np.random.default_rng(0)
    k, v, mask = prefix_cache(bundles["plain"], rng)
    m = bundles["plain"].manifest
    noise = rng.standard_normal((m.horizon, m.action_dim)).astype(np.float32)
    committed = np.clip(rng.standard_normal((m.horizon, m.action_dim)), -1, 1).astype(np.float32)
    runs = variants(bundles, [int(d) for d in args.delays.split(",")])
    times: dict[str, list[float]] = {label: [] for label, _, _ in runs}
    for round_ in range(args.warmup + args.iters):
        for i in rng.permutation(len(runs)):
            label, policy, d = runs[i]
            feed = expert_feed(noise, k, v, mask, committed, d)
            if policy.manifest.rtc is None:
                feed = {name: feed[name] for name in LEGACY_EXPERT_INPUTS}
            t0 = time.perf_counter()
            policy.experts[0].run(list(EXPERT_OUTPUTS), feed)
            if round_ >= args.warmup:
                times[label].append((time.perf_counter() - t0) * 1e3)
    base = summary(times["plain d=0"])["p50"]
    report = {
        label: {**summary(ms), "ratio_to_plain_d0": summary(ms)["p50"] / base, "method": (policy.manifest.rtc or {}).get("method")}
        for (label, policy, _), ms in zip(runs, times.values())
    }
    table = Table(title=f"expert graph, one chunk ({m.steps} Euler steps), {args.iters} rounds, {args.threads} thread(s)")
    for col in ("graph", "method", "p50 ms", "p95 ms", "p50 / plain d=0"):
        table.add_column(col)
    for label, r in report.items():
        table.add_row(label, str(r["method"]), f"{r['p50']:.2f}", f"{r['p95']:.2f}", f"{r['ratio_to_plain_d0']:.3f}")
    Console().print(table)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
