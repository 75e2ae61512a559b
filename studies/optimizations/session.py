"""How a session is made and called: graph optimization levels, a saved optimized graph, IO binding."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from kinrt_edge.core.graph_io import CACHE_INPUTS, EXPERT_OUTPUTS, PREFIX_OUTPUTS, RTC_INPUTS, expert_feed
from kinrt_edge.runtime.policy import session_options
from studies.optimizations.timing import LEVELS, Inputs, interleaved, open_session


def study_opt_level(threads: int, rounds: int, inputs: Inputs, **_) -> dict:
    """Session creation time and run time at each ORT graph optimization level, per graph.

    Returns {prefix, expert}: each session_create_ms {level}, ms {level}, ratio_vs_all.
    """
    out = {}
    for graph, path, feed in inputs.graphs():
        sessions, load_ms = {}, {}
        for level in LEVELS:
            t = time.perf_counter()
            sessions[level] = open_session(path, threads, level=level)
            load_ms[level] = (time.perf_counter() - t) * 1e3
        variants = {level: (lambda s=s, f=feed: s.run(None, f)) for level, s in reversed(sessions.items())}  # "all" first: the base
        out[graph] = {"session_create_ms": load_ms, **interleaved(variants, rounds)}
    return out


def study_saved_model(threads: int, rounds: int, inputs: Inputs, **_) -> dict:
    """ORT's optimized graph saved once (extended level: 'all' adds CPU-specific layouts) and loaded from disk.

    Returns what, session_create_ms_p50_of_3 {optimize at load, load saved}, max_abs_diff, original_bytes,
    saved_bytes, ms {optimize at load, load saved}, ratio_vs_optimize at load.
    """
    path, feed = inputs.expert_path, inputs.expert_feed
    with tempfile.TemporaryDirectory() as tmp:
        saved = Path(tmp) / "expert_0.opt.onnx"
        opts = session_options(threads)
        opts.graph_optimization_level = LEVELS["extended"]
        opts.optimized_model_filepath = str(saved)
        opts.add_session_config_entry("session.optimized_model_external_initializers_file_name", "expert_0.opt.data")
        opts.add_session_config_entry("session.optimized_model_external_initializers_min_size_in_bytes", "1024")
        ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])  # writes `saved`
        create = {}
        for name, p in (("optimize at load", path), ("load saved", saved)):
            times = []
            for _ in range(3):
                t = time.perf_counter()
                open_session(p, threads)
                times.append((time.perf_counter() - t) * 1e3)
            create[name] = float(np.median(times))
        original, loaded = open_session(path, threads), open_session(saved, threads)
        run = interleaved({"optimize at load": lambda: original.run(None, feed), "load saved": lambda: loaded.run(None, feed)}, rounds)
        err = float(np.abs(original.run(None, feed)[0] - loaded.run(None, feed)[0]).max())
        # the expert's own files plus the weights it shares with the other experts
        sizes = {
            "original_bytes": sum(f.stat().st_size for f in path.parent.glob(f"{path.stem}.*"))
            + (path.parent / "experts_shared.data").stat().st_size,
            "saved_bytes": sum(f.stat().st_size for f in Path(tmp).iterdir()),
        }
    return {"what": "expert graph 0", "session_create_ms_p50_of_3": create, "max_abs_diff": err, **sizes, **run}


def study_io_binding(rounds: int, inputs: Inputs, **_) -> dict:
    """Prefix outputs stay OrtValues and are bound to the expert session; its output buffer is preallocated.

    Returns what, max_abs_diff, ms {run(), io binding}, ratio_vs_run().
    """
    p = inputs.policy
    prefix, expert = p.prefix, p.experts[0]
    feed, noise = inputs.prefix_feed, inputs.expert_feed["noise"]
    pb, eb = prefix.io_binding(), expert.io_binding()
    out_value = ort.OrtValue.ortvalue_from_numpy(np.empty_like(noise))
    noise_value = ort.OrtValue.ortvalue_from_numpy(noise)

    def plain():
        k, v, mask, _, _ = prefix.run(list(PREFIX_OUTPUTS), feed)
        return expert.run(list(EXPERT_OUTPUTS), expert_feed(noise, k, v, mask))[0]

    def bound():
        pb.clear_binding_inputs()
        for name, value in feed.items():
            pb.bind_cpu_input(name, value)
        for name in PREFIX_OUTPUTS:
            pb.bind_output(name)
        prefix.run_with_iobinding(pb)
        outs = dict(zip(PREFIX_OUTPUTS, pb.get_outputs()))
        eb.bind_ortvalue_input("noise", noise_value)
        for name in CACHE_INPUTS:
            eb.bind_ortvalue_input(name, outs[name])
        for name in RTC_INPUTS:  # nothing committed
            eb.bind_cpu_input(name, inputs.expert_feed[name])
        eb.bind_ortvalue_output(EXPERT_OUTPUTS[0], out_value)
        expert.run_with_iobinding(eb)
        return out_value.numpy()

    err = float(np.abs(plain() - bound()).max())
    return {"what": "prefix + expert 0 session calls", "max_abs_diff": err, **interleaved({"run()": plain, "io binding": bound}, rounds)}
