"""Fewer, larger kernels: ORT's transformer optimizer and our own fusing rewrites on the bundle's graphs.

The rewrites are the exporter's own (export/fusions.py; `export --no-fuse` writes the graphs without them, which is
what this study starts from). Nothing here changes a bundle: each variant is a rewritten copy in a temporary folder,
checked for parity against the graph as given and timed against it interleaved (1 and N intra-op threads).

Variants, per graph (prefix, expert 0):
  original            the bundle's graph
  ort:<type>:o<lvl>   onnxruntime.transformers.optimizer.optimize_model, model_type <type>, opt_level <lvl>,
                      only_onnxruntime=False (ORT 1.32 has no "gemma" type; gpt2, bert, phi, qwen3 tried)
  rmsnorm             x * 1/sqrt(mean(x^2) + eps)  ->  SimplifiedLayerNormalization(x, ones)  (ORT's, onnx domain)
  rmsnorm_onnx23      the same  ->  ONNX RMSNormalization (opset 23)
  skip_rmsnorm        rmsnorm, and residual Add + norm  ->  com.microsoft SkipSimplifiedLayerNormalization
  rotary              rotate-half RoPE (Slice, 4 Mul, Sub, Add, Concat)  ->  ONNX RotaryEmbedding (opset 23)
  attention           attend()'s grouped form (Reshape to 5D, MatMul, Div, Where, Softmax, MatMul, Reshape)
                      ->  ONNX Attention (opset 23: GQA heads and a boolean mask, not causal)
  all                 skip_rmsnorm + rotary + attention

Why opset-23 ops rather than com.microsoft ones: export/fusions.py.
"""

from __future__ import annotations

import collections
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir
import onnxruntime as ort
from onnx_ir.passes import common as common_passes

from export.fusions import constant, fold_small, fuse_attention, fuse_rmsnorm, fuse_rotary, initializer
from kinrt_edge.runtime.policy import session_options
from studies.optimizations.timing import Inputs, interleaved

PARITY_TOLERANCE = 1e-4  # the exporter's fp32 tolerance: a variant over it is reported under rejected, not timed
ORT_MODEL_TYPES = ("gpt2", "bert", "phi", "qwen3")
ORT_OPT_LEVELS = (0, 1)
# the op types a fusion leaves behind, counted in every variant (graph as written, and as ORT runs it)
FUSED_OPS = (
    "SimplifiedLayerNormalization",
    "SkipSimplifiedLayerNormalization",
    "RMSNormalization",
    "RotaryEmbedding",
    "Attention",
    "MultiHeadAttention",
    "GroupQueryAttention",
    "LayerNormalization",
    "SkipLayerNormalization",
    "FastGelu",
    "BiasGelu",
    "Gelu",
    "FusedMatMul",
)
REWRITES: dict[str, Callable[[ir.Model], dict[str, int]]] = {
    "rmsnorm": lambda m: {"rmsnorm": fuse_rmsnorm(m)},
    "rmsnorm_onnx23": lambda m: {"rmsnorm": fuse_rmsnorm(m, "onnx23")},
    "skip_rmsnorm": lambda m: {"rmsnorm": fuse_rmsnorm(m, skip=True)},
    "rotary": lambda m: {"rotary": fuse_rotary(m)},
    "attention": lambda m: {"attention": fuse_attention(m)},
    # rotary first: its Concat feeds attention's K Concat, untouched by the attention match either way
    "all": lambda m: {"rotary": fuse_rotary(m), "attention": fuse_attention(m), "rmsnorm": fuse_rmsnorm(m, skip=True)},
    # the time constants folded first: the norms then take adaRMS's (1 + scale) as gamma, as ORT's optimizer does
    "fold": lambda m: {"folded": fold_small(m)},
    "fold+skip_rmsnorm": lambda m: {"folded": fold_small(m), "rmsnorm": fuse_rmsnorm(m, skip=True)},
    "fold+all": lambda m: {"folded": fold_small(m), **REWRITES["all"](m)},
}


def rewrite(path: Path, name: str, out: Path) -> dict[str, int]:
    """Apply REWRITES[name] to the graph at `path`, write it to `out` (weights beside it): matches per fusion."""
    model = ir.load(path)
    counts = REWRITES[name](model)
    for cleanup in (common_passes.RemoveUnusedNodesPass(), common_passes.TopologicalSortPass()):
        cleanup(model)
    ir.save(model, out, external_data=out.with_suffix(".data").name)
    return counts


def ort_optimize(path: Path, model_type: str, level: int, num_heads: int, hidden: int, out: Path) -> None:
    """ORT's transformer optimizer with its default fusion options for `model_type`; written to `out`."""
    from onnxruntime.transformers.fusion_options import FusionOptions
    from onnxruntime.transformers.optimizer import optimize_model

    opts = FusionOptions(model_type)
    opts.enable_gelu_approximation = False  # changes numerics (tanh GELU is already what the graph computes)
    opt = optimize_model(
        str(path), model_type, num_heads, hidden, optimization_options=opts, opt_level=level, only_onnxruntime=False, use_gpu=False
    )
    onnx.save(opt.model, str(out), save_as_external_data=True, location=out.with_suffix(".data").name, size_threshold=1024)


def gamma_1d(path: Path, out: Path) -> bool:
    """Reshape constant (1, .., 1, W) gammas of (Skip)SimplifiedLayerNormalization to (W,); False if there was none."""
    model, changed = ir.load(path), False
    for node in model.graph:
        slot = {"SimplifiedLayerNormalization": 1, "SkipSimplifiedLayerNormalization": 2}.get(node.op_type)
        gamma = constant(node.inputs[slot]) if slot is not None and len(node.inputs) > slot else None
        if gamma is None or gamma.ndim == 1 or gamma.size != gamma.shape[-1]:
            continue
        node.replace_input_with(slot, initializer(model.graph, f"{node.inputs[slot].name}.1d", gamma.reshape(-1).astype(np.float32)))
        changed = True
    if changed:
        common_passes.RemoveUnusedNodesPass()(model)
        ir.save(model, out, external_data=out.with_suffix(".data").name)
    return changed


# --- figures --------------------------------------------------------------------------------------------------


def op_counts(path: Path) -> collections.Counter:
    return collections.Counter(n.op_type for n in onnx.load(str(path), load_external_data=False).graph.node)


def kernel_counts(path: Path, tmp: Path) -> collections.Counter:
    """The op types as ORT runs them (level all, one kernel per node): what the profile counts."""
    saved = tmp / f"{path.stem}.ort.onnx"
    opts = session_options(1)
    opts.optimized_model_filepath = str(saved)
    opts.add_session_config_entry("session.optimized_model_external_initializers_file_name", saved.stem + ".data")
    opts.add_session_config_entry("session.optimized_model_external_initializers_min_size_in_bytes", "1024")
    ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    return op_counts(saved)


def _fused(counts: collections.Counter) -> dict[str, int]:
    return {op: counts[op] for op in FUSED_OPS if counts[op]}


def _session(path: Path, threads: int) -> ort.InferenceSession:
    opts = session_options(threads)
    opts.log_severity_level = 3  # a variant ORT refuses is reported under rejected, not logged as an error
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def study_graph(
    graph: str, path: Path, feed: dict, threads_list: tuple[int, ...], rounds: int, num_heads: int, hidden: int, ort_types=ORT_MODEL_TYPES
) -> dict:
    """Every variant of one graph: what fused, parity, node and kernel counts, then the p50s of the parity-clean ones.

    Returns what, variants {name: nodes, kernels, fused_ops, kernels_fused_ops, matches?, max_abs_diff},
    rejected {name: why}, threads_<n> {ms, ratio_vs_original} for each n.
    """
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        paths: dict[str, Path] = {"original": path}
        matches: dict[str, dict[str, int]] = {}
        rejected: dict[str, str] = {}
        for mt in ort_types:
            for level in ORT_OPT_LEVELS:
                name = f"ort:{mt}:o{level}"
                out = tmp / f"ort_{mt}_{level}.onnx"
                try:
                    ort_optimize(path, mt, level, num_heads, hidden, out)
                    paths[name] = out
                except Exception as err:  # a fusion script that crashes on these graphs is a finding
                    rejected[name] = f"optimizer failed: {type(err).__name__}: {err}"[:300]
                    continue
                fixed = tmp / f"ort_{mt}_{level}_1d.onnx"
                if gamma_1d(out, fixed):  # it took the adaRMS scale (1, 1, W) as gamma: ORT's kernels want (W,)
                    paths[name + "+1d"] = fixed
        for name in REWRITES:
            out = tmp / f"rw_{name}.onnx"
            matches[name] = rewrite(path, name, out)
            paths[name] = out
        reference = None
        variants: dict[str, dict] = {}
        names: dict[str, list[str]] = {}
        for name, p in list(paths.items()):
            counts = op_counts(p)
            variants[name] = {"nodes": sum(counts.values()), "fused_ops": _fused(counts)}
            try:
                sess = _session(p, 1)
                names[name] = [i.name for i in sess.get_inputs()]  # a legacy bundle's expert graph has 4 inputs
                got = sess.run(None, {i: feed[i] for i in names[name]})[0]
            except Exception as err:  # ORT refusing a fused graph is a finding; the rest goes on
                if name == "original":
                    raise
                rejected[name] = f"ORT cannot run it: {type(err).__name__}: {err}"[:300]
                paths.pop(name)
                continue
            reference = got if reference is None else reference
            if got.shape != reference.shape:
                rejected[name] = f"output shape {got.shape}, not {reference.shape}"
                paths.pop(name)
                continue
            kernels = kernel_counts(p, tmp)
            err = float(np.abs(got.astype(np.float64) - reference).max())
            variants[name].update(
                kernels=sum(kernels.values()),
                kernels_fused_ops=_fused(kernels),
                max_abs_diff=err,
                **({"matches": matches[name]} if name in matches else {}),
            )
            if not err <= PARITY_TOLERANCE:  # `not <=`: NaN fails
                rejected[name] = f"parity {err:.3g} > {PARITY_TOLERANCE:g}"
                variants[name]["max_abs_diff"] = err if np.isfinite(err) else None  # the report is strict JSON
        timed = [n for n in paths if n not in rejected]
        out: dict = {"what": f"{graph} graph", "variants": variants, "rejected": rejected}
        for threads in threads_list:
            sessions = {n: _session(paths[n], threads) for n in timed}
            feeds = {n: {i: feed[i] for i in names[n]} for n in timed}
            calls = {n: (lambda s=sessions[n], f=feeds[n]: s.run(None, f)) for n in timed}
            out[f"threads_{threads}"] = interleaved(calls, rounds)
            del sessions
    return out


def study_fusions(threads: int, rounds: int, inputs: Inputs, **_) -> dict:
    """The variants of the module docstring on the prefix graph and expert graph 0, timed at 1 and `threads` threads.

    Returns {prefix, expert}: each what, variants, rejected, threads_1, threads_<threads> (see study_graph).
    """
    cfg = inputs.policy.manifest.config
    threads_list = tuple(dict.fromkeys((1, threads)))
    # ORT's optimizer wants the attention's heads and hidden size; both streams use num_heads x head_dim
    return {g: study_graph(g, p, f, threads_list, rounds, cfg.num_heads, cfg.num_heads * cfg.head_dim) for g, p, f in inputs.graphs()}


def table(result: dict):
    """A rich Table of the study: one row per graph and variant."""
    from rich.table import Table

    t = Table(title="kernel fusions: nodes, kernels ORT runs, parity, p50 ratio vs original (< 1: faster)")
    thread_keys = sorted({k for g in result.values() for k in g if k.startswith("threads_")})
    for col in ("graph", "variant", "fused (as ORT runs it)", "nodes", "kernels", "max |diff|", *(f"{k[8:]} thr" for k in thread_keys)):
        t.add_column(col)
    for graph, g in result.items():
        for name, v in g["variants"].items():
            ratios = [g[k]["ratio_vs_original"].get(name) for k in thread_keys]
            cells = ["rejected" if name in g["rejected"] else (f"{r:.3f}" if r is not None else "-") for r in ratios]
            fused = ", ".join(f"{op} {n}" for op, n in v.get("kernels_fused_ops", v["fused_ops"]).items())
            diff = f"{v['max_abs_diff']:.1e}" if v.get("max_abs_diff") is not None else "-"
            t.add_row(graph, name, fused, str(v["nodes"]), str(v.get("kernels", "-")), diff, *cells)
    return t
