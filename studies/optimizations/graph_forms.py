"""Other shapes of the expert graph: separate instead of folded FFNs, one Euler step per call instead of T unrolled."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

from export.quantize import prepare_for_quantization
from kinrt_edge.core.graph_io import CACHE_INPUTS
from studies.optimizations.timing import Inputs, interleaved, open_session


def study_ffn(threads: int, rounds: int, inputs: Inputs, **_) -> dict:
    """Separate FFNs: the exact rewrite MatMul(x, Concat(shared, expert)) -> two MatMuls (export/quantize.py).

    Returns what, max_abs_diff, ms {folded, separate}, ratio_vs_folded.
    """
    path, feed = inputs.expert_path, inputs.expert_feed
    with tempfile.TemporaryDirectory() as tmp:
        separate = Path(tmp) / "separate.onnx"
        onnx.save(prepare_for_quantization(onnx.load(str(path))), str(separate), save_as_external_data=True, location="separate.data")
        folded_s, separate_s = open_session(path, threads), open_session(separate, threads)
        err = float(np.abs(folded_s.run(None, feed)[0] - separate_s.run(None, feed)[0]).max())
        return {
            "what": "expert graph 0, T steps",
            "max_abs_diff": err,
            **interleaved({"folded": lambda: folded_s.run(None, feed), "separate": lambda: separate_s.run(None, feed)}, rounds),
        }


def study_unrolled(threads: int, rounds: int, inputs: Inputs, checkpoint: Path | None = None, **_) -> dict:
    """The bundle's T unrolled steps vs one session call per step, plain and with K/V bound once.

    Returns what, max_abs_diff, graph_bytes {unrolled, step}, ms {unrolled, per-step calls, per-step, K/V bound once},
    ratio_vs_unrolled; or {skipped} without a checkpoint.
    """
    if checkpoint is None:
        return {"skipped": "needs --checkpoint (the per-step graph is exported from the torch policy)"}
    from studies.optimizations.step_graph import export_step_graph  # imports torch: only this study needs it

    m = inputs.policy.manifest
    with tempfile.TemporaryDirectory() as tmp:
        step_path, layer_mods, final_mods = export_step_graph(checkpoint, m.steps, Path(tmp))
        step = open_session(step_path, threads)
        unrolled = inputs.policy.experts[0]
        feed = inputs.expert_feed
        shared = {k: feed[k] for k in CACHE_INPUTS}  # the prefix K/V and mask: the same for every step

        def per_call():  # numpy in, numpy out, every step
            x = feed["noise"]
            for i in range(m.steps):
                x = step.run(None, {"x": x, **shared, "layer_mods": layer_mods[i], "final_mods": final_mods[i]})[0]
            return x

        binding = step.io_binding()
        prefix_values = {k: ort.OrtValue.ortvalue_from_numpy(v) for k, v in shared.items()}
        mods = [(ort.OrtValue.ortvalue_from_numpy(layer_mods[i]), ort.OrtValue.ortvalue_from_numpy(final_mods[i])) for i in range(m.steps)]
        xs = [ort.OrtValue.ortvalue_from_numpy(feed["noise"].copy()), ort.OrtValue.ortvalue_from_numpy(np.empty_like(feed["noise"]))]
        for k, v in prefix_values.items():  # bound once for all steps
            binding.bind_ortvalue_input(k, v)

        def per_call_bound():  # x ping-pongs between two preallocated buffers
            xs[0].update_inplace(feed["noise"])
            for i in range(m.steps):
                src, dst = xs[i % 2], xs[(i + 1) % 2]
                binding.bind_ortvalue_input("x", src)
                binding.bind_ortvalue_input("layer_mods", mods[i][0])
                binding.bind_ortvalue_input("final_mods", mods[i][1])
                binding.bind_ortvalue_output("x_next", dst)
                step.run_with_iobinding(binding)
            return xs[m.steps % 2].numpy()

        ref = unrolled.run(None, feed)[0]
        err = max(float(np.abs(per_call() - ref).max()), float(np.abs(per_call_bound() - ref).max()))
        return {
            "what": f"denoising, T={m.steps}",
            "max_abs_diff": err,
            "graph_bytes": {"unrolled": inputs.expert_path.stat().st_size, "step": step_path.stat().st_size},
            **interleaved(
                {"unrolled": lambda: unrolled.run(None, feed), "per-step calls": per_call, "per-step, K/V bound once": per_call_bound},
                rounds,
            ),
        }
