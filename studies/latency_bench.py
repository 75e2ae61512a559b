"""What serving costs: round trip of ``kinrt-edge serve`` on the loopback, one and four clients at once, beside the
in-process ``Policy.infer`` of the same bundle in the same run.

    python -m studies latency_bench [--bundle DIR] [--requests 40] [--threads 2] [--json out.json]

The server runs in this process (its own event loop thread and inference worker, as ``serve`` runs them); each client
is a ``RemotePolicy`` (the robot's side) on its own thread. With four clients the requests queue behind one another's
inferences (one at a time, by design), so their round trip is about four inferences.
"""

from __future__ import annotations

import argparse
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from kinrt_edge.core.fsio import write_json
from kinrt_edge.runtime.bundle import resolve_bundle
from kinrt_edge.runtime.policy import Policy
from kinrt_edge.runtime.remote_policy import RemotePolicy
from kinrt_edge.serving.serve import ServeOptions, make_server
from kinrt_edge.serving.server_loop import BackgroundServer

WARMUP = 3


def _observation(policy: Policy, seed: int):
    rng = np.random.default_rng(seed)
    size = policy.manifest.image_size
    images = {name: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for name in policy.manifest.camera_names}
    return images, "press the button", policy.state_stats.mean.astype(np.float32)


def _stats(values) -> dict:
    return {"n": len(values), "p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99))}


def _clients(url: str, policy: Policy, clients: int, requests: int) -> dict:
    """``clients`` RemotePolicy clients in parallel, ``requests`` each after a warm-up: round trips and server figures."""
    start = threading.Barrier(clients)

    def one(c: int):
        remote = RemotePolicy(url, timeout_s=60)
        obs = _observation(policy, c)
        try:
            for _ in range(WARMUP):
                remote.infer(*obs)
            start.wait(timeout=60)
            return [remote.infer(*obs).timings_ms for _ in range(requests)]
        finally:
            remote.close()

    with ThreadPoolExecutor(clients) as pool:
        rows = [t for rows in pool.map(one, range(clients)) for t in rows]
    return {stage: _stats([t[stage] for t in rows]) for stage in ("round_trip", "server_infer", "server_queue")}


def run(bundle: Path | None, requests: int, threads: int) -> dict:
    bundle_dir = resolve_bundle(bundle)
    policy = Policy.load(bundle_dir, threads=threads)
    obs = _observation(policy, 0)
    for _ in range(WARMUP):
        policy.infer(*obs)
    local = []
    for _ in range(requests):
        t0 = time.perf_counter()
        policy.infer(*obs)
        local.append((time.perf_counter() - t0) * 1e3)
    server = make_server(policy, ServeOptions(host="127.0.0.1", port=0))
    try:
        with BackgroundServer(server) as running:
            url = f"ws://127.0.0.1:{running.port}"
            one = _clients(url, policy, 1, requests)
            four = _clients(url, policy, 4, requests)
    finally:
        server.service.close()
    return {
        "bundle": str(bundle_dir),
        "threads": threads,
        "cores": os.cpu_count(),
        "requests_per_client": requests,
        "in_process_infer_ms": _stats(local),
        "serve_1_client_ms": one,
        "serve_4_clients_ms": four,
    }


def print_report(report: dict, console: Console) -> None:
    table = Table(
        title=f"serve latency, {report['bundle']} ({report['threads']} ORT threads, {report['cores']} cores, loopback, "
        f"{report['requests_per_client']} requests per client)"
    )
    for column in ("", "round trip p50 ms", "p99 ms", "server infer p50 ms", "server queue p50 ms"):
        table.add_column(column, justify="right" if column else "left")
    local = report["in_process_infer_ms"]
    table.add_row("in-process Policy.infer", f"{local['p50']:.1f}", f"{local['p99']:.1f}", "", "")
    for label, key in (("serve, 1 client", "serve_1_client_ms"), ("serve, 4 parallel clients", "serve_4_clients_ms")):
        r = report[key]
        table.add_row(
            label,
            f"{r['round_trip']['p50']:.1f}",
            f"{r['round_trip']['p99']:.1f}",
            f"{r['server_infer']['p50']:.1f}",
            f"{r['server_queue']['p50']:.1f}",
        )
    console.print(table)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", type=Path, default=None, help="bundle folder (default: the embedded one)")
    parser.add_argument("--requests", type=int, default=40, help="timed requests per client (after 3 untimed)")
    parser.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1), help="ONNX Runtime intra-op threads")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    args = parser.parse_args(argv)
    report = run(args.bundle, args.requests, args.threads)
    print_report(report, Console())
    if args.json:
        write_json(args.json, report)


if __name__ == "__main__":
    main()
