"""A bundle's chunk as the robot runs it, with nothing else: load time, per-stage milliseconds, resident memory.

    python -m studies bundle_chunk BUNDLE [--experts 0] [--chunks 3] [--threads 2]

For bundles too large for `kinrt-edge bench` (which runs torch beside ONNX Runtime): a full-size KinRT bundle
(BENCHMARKS.md, "Full size"). Camera frames are 640x480 (the DIYRobot's), the state random within its statistics.
``--experts``: load only these expert graphs (all by default; the chunks use the first loaded).
"""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

import numpy as np

from kinrt_edge.runtime.policy import Policy


def memory_gib(key: str) -> float:
    """VmRSS (now) or VmHWM (peak) of this process, GiB."""
    return int(re.search(rf"{key}:\s+(\d+)", Path("/proc/self/status").read_text()).group(1)) / 2**20


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundle", type=Path)
    parser.add_argument("--experts", help="comma-separated expert graphs to load (default: all)")
    parser.add_argument("--chunks", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    experts = None if args.experts is None else [int(e) for e in args.experts.split(",")]
    t0 = time.perf_counter()
    policy = Policy.load(args.bundle, threads=args.threads, experts=experts)
    report = {"load_s": time.perf_counter() - t0, "loaded_rss_gib": memory_gib("VmRSS"), "chunks_ms": []}
    rng = np.random.default_rng(0)
    m = policy.manifest
    images = {c: rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for c in m.camera_names}
    state = policy.state_stats.unnormalize(rng.uniform(-0.8, 0.8, m.robot_dim), m.config.norm_mode)
    for i in range(args.chunks):
        out = policy.infer(images, "pick up the box", state, seed=i, expert=policy.loaded_experts[0])
        report["chunks_ms"].append(out.timings_ms)
        print(f"chunk {i}: " + ", ".join(f"{k} {v:.1f} ms" for k, v in out.timings_ms.items()), flush=True)
    report.update(rss_gib=memory_gib("VmRSS"), peak_rss_gib=memory_gib("VmHWM"))
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
