"""Where the time goes: ORT's per-op profile of the prefix and expert graphs (not a comparison)."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import onnxruntime as ort

from kinrt_edge.runtime.policy import session_options
from studies.optimizations.timing import Inputs

TOP_OPS = 12


def study_profile(threads: int, rounds: int, inputs: Inputs, **_) -> dict:
    """Share of kernel time per op type (the top TOP_OPS), and node count, per graph.

    Returns {prefix, expert}: each run_ms_mean, kernel_ms_per_run, nodes_per_run, share_of_kernel_time {op type}.
    """
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for graph, path, feed in inputs.graphs():
            opts = session_options(threads)
            opts.enable_profiling = True
            opts.profile_file_prefix = str(Path(tmp) / graph)
            session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
            for _ in range(rounds + 1):
                session.run(None, feed)
            events = json.loads(Path(session.end_profiling()).read_text())
            runs = [e["dur"] for e in events if e.get("cat") == "Session" and e["name"] == "model_run"][1:]  # skip the first run
            kernels = [e for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")]
            per_op: dict[str, float] = {}
            for e in kernels:
                per_op[e["args"]["op_name"]] = per_op.get(e["args"]["op_name"], 0.0) + e["dur"]
            total = sum(per_op.values())
            top = sorted(per_op.items(), key=lambda kv: -kv[1])[:TOP_OPS]
            out[graph] = {
                "run_ms_mean": float(np.mean(runs)) / 1e3,
                "kernel_ms_per_run": total / (rounds + 1) / 1e3,
                "nodes_per_run": len(kernels) / (rounds + 1),
                "share_of_kernel_time": {op: us / total for op, us in top},
            }
    return out
