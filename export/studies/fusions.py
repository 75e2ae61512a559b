"""Fewer, larger kernels (issue 16): ORT's transformer optimizer and our own fusing rewrites on the bundle's graphs.

Nothing here changes what the exporter writes: each variant is a rewritten copy in a temporary folder, checked for
parity against the graph as shipped and timed against it interleaved (1 and N intra-op threads).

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

Why ONNX opset-23 ops for rotary and attention rather than com.microsoft ones: the expert's heads share one K/V head
(MQA) and attend non-causally to prefix + chunk; GroupQueryAttention is causal only and MultiHeadAttention needs as
many K/V heads as query heads (an Expand per layer and step); opset-23 Attention takes both as they are, and opset-23
RotaryEmbedding takes the graph's own (B, S, hd/2) cos/sin (no position table to build). The graphs are opset 20;
the bump to 23 changes no op they use (checked by parity).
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
import onnxscript.optimizer
from onnx_ir.passes import common as common_passes

from export.studies.timing import Inputs, interleaved
from kinrt_edge.runtime.policy import session_options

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
MS = "com.microsoft"
FOLD_OUTPUT = 4096  # elements: the time constants (W per step) fold, the weights (W x 2h) do not


# --- matching helpers -------------------------------------------------------------------------------------------


def _const(value: ir.Value | None) -> np.ndarray | None:
    if value is None or value.const_value is None:
        return None
    return value.const_value.numpy()


def _prod(value: ir.Value | None, op: str) -> ir.Node | None:
    """value's producer if it is an `op` node (default domain) whose outputs feed nothing else: safe to delete."""
    node = None if value is None else value.producer()
    if node is None or node.op_type != op or node.domain not in ("", "ai.onnx"):
        return None
    return node if all(len(out.uses()) <= 1 for out in node.outputs) else None


def _scalar(value: ir.Value | None) -> float | None:
    c = _const(value)
    return float(c.reshape(())) if c is not None and c.size == 1 else None


def _initializer(graph: ir.Graph, name: str, array: np.ndarray) -> ir.Value:
    if name in graph.initializers:
        return graph.initializers[name]
    value = ir.Value(
        name=name,
        const_value=ir.tensor(array, name=name),
        shape=ir.Shape(array.shape),
        type=ir.TensorType(ir.DataType.FLOAT if array.dtype == np.float32 else ir.DataType.INT64),
    )
    graph.register_initializer(value)
    return value


def _rank(value: ir.Value) -> int | None:
    return None if value.shape is None else len(value.shape)


# --- RMSNorm --------------------------------------------------------------------------------------------------


def _match_rms(mul: ir.Node):
    """Mul(x, Reciprocal(Sqrt(Add(ReduceMean(Pow(x, 2), [-1]), eps)))) as export.model writes RMSNorm: (x, eps, nodes)."""
    if mul.op_type != "Mul":
        return None
    for xi in (0, 1):
        x, r = mul.inputs[xi], mul.inputs[1 - xi]
        rec = _prod(r, "Reciprocal")
        sq = rec and _prod(rec.inputs[0], "Sqrt")
        add = sq and _prod(sq.inputs[0], "Add")
        if not add:
            continue
        for mi in (0, 1):
            eps, rm = _scalar(add.inputs[1 - mi]), _prod(add.inputs[mi], "ReduceMean")
            if eps is None or rm is None or rm.attributes.get_int("keepdims", 1) != 1:
                continue
            axes, rank = _const(rm.inputs[1]) if len(rm.inputs) > 1 else None, _rank(x)
            pw = _prod(rm.inputs[0], "Pow")
            if axes is None or rank is None or [int(a) % rank for a in axes.reshape(-1)] != [rank - 1]:
                continue
            if pw is None or pw.inputs[0] is not x or _scalar(pw.inputs[1]) != 2.0:
                continue
            return x, eps, [pw, rm, add, sq, rec, mul]
    return None


def fuse_rmsnorm(model: ir.Model, form: str = "sln", skip: bool = False) -> int:
    """RMSNorm -> SimplifiedLayerNormalization (form "sln") or ONNX RMSNormalization ("onnx23"), scale ones (the
    adaRMS scale/shift that follow are per step, computed in the graph, so they stay Mul/Add). skip: a residual
    Add(a, b) of equal shapes feeding the norm becomes SkipSimplifiedLayerNormalization, whose 4th output is the sum."""
    graph, count = model.graph, 0
    if form == "onnx23":
        graph.opset_imports[""] = max(graph.opset_imports.get("", 0), 23)
    if skip:
        graph.opset_imports[MS] = 1
    for mul in list(graph):
        match = _match_rms(mul)
        if match is None:
            continue
        x, eps, _ = match
        width = x.shape[-1]
        if not isinstance(width, int):
            continue
        ones = _initializer(graph, f"fusions.ones_{width}", np.ones(width, np.float32))
        res = x.producer()
        same = lambda a, b: a.shape is not None and b.shape is not None and list(a.shape) == list(b.shape)  # noqa: E731
        if (
            skip
            and res is not None
            and res.op_type == "Add"
            and all(v is not None for v in res.inputs)
            and same(res.inputs[0], res.inputs[1])
            and same(res.inputs[0], x)
        ):
            node = ir.node(
                "SkipSimplifiedLayerNormalization", [res.inputs[0], res.inputs[1], ones], {"epsilon": eps}, domain=MS, num_outputs=4
            )
            graph.insert_before(mul, node)
            node.outputs[3].shape, node.outputs[3].type = x.shape, x.type  # the next norm's skip match reads shapes
            x.replace_all_uses_with(node.outputs[3], replace_graph_outputs=True)  # the residual stream goes on from the sum
        else:
            op = "RMSNormalization" if form == "onnx23" else "SimplifiedLayerNormalization"
            node = ir.node(op, [x, ones], {"axis": -1, "epsilon": eps}, num_outputs=1)
            graph.insert_before(mul, node)
        node.outputs[0].shape, node.outputs[0].type = mul.outputs[0].shape, mul.outputs[0].type
        mul.outputs[0].replace_all_uses_with(node.outputs[0], replace_graph_outputs=True)
        _absorb_scale(graph, node, width)
        count += 1
    return count


def _absorb_scale(graph: ir.Graph, norm: ir.Node, width: int) -> None:
    """norm(x) * g with g a constant of W elements (Gemma's 1 + weight; adaRMS's 1 + scale once folded) -> gamma = g."""
    y = norm.outputs[0]
    uses = y.uses()
    if len(uses) != 1 or uses[0].node.op_type != "Mul":
        return
    mul = uses[0].node
    g = _const(mul.inputs[1 - uses[0].idx])
    if (
        g is None
        or g.size != width
        or g.shape[-1:] != (width,)
        or mul.outputs[0].shape is None
        or list(mul.outputs[0].shape) != list(y.shape or [])
    ):
        return
    norm.replace_input_with(
        2 if norm.op_type.startswith("Skip") else 1,
        _initializer(graph, f"{mul.outputs[0].name}.gamma", g.reshape(width).astype(np.float32)),
    )
    mul.outputs[0].replace_all_uses_with(y, replace_graph_outputs=True)


def fold_small(model: ir.Model) -> int:
    """Fold what is computed from constants into outputs of at most FOLD_OUTPUT elements: the per-step adaRMS
    scale/shift/gate (1, 1, W) slices of the modulation tables, which the exporter's 1024-element input limit leaves
    as Gather chains. The FFN's Concat(shared, expert) stays (its output is large): the bundle's sharing survives."""
    before = len(model.graph)
    onnxscript.optimizer.fold_constants(model, input_size_limit=1 << 30, output_size_limit=FOLD_OUTPUT)
    common_passes.RemoveUnusedNodesPass()(model)
    return before - len(model.graph)  # nodes folded away


# --- rotary ---------------------------------------------------------------------------------------------------


def _trig(value: ir.Value) -> tuple[str, ir.Value] | None:
    """Unsqueeze(Cos|Sin(angles), [1]) -> ("Cos"|"Sin", the (B, S, half) Cos/Sin output). Not _prod: shared by many."""
    base = _unsq(value, [1])
    node = None if base is None else base.producer()
    if node is None or node.op_type not in ("Cos", "Sin") or _rank(base) != 3:
        return None
    return node.op_type, base


def _split_mul(value: ir.Value):
    """Mul(data, trig) in either order -> (data, kind, trig base)."""
    mul = _prod(value, "Mul")
    if mul is None:
        return None
    for di in (0, 1):
        t = _trig(mul.inputs[1 - di])
        if t:
            return mul.inputs[di], t[0], t[1], mul
    return None


def _halves(a: ir.Value, b: ir.Value):
    """a = x[..., :half], b = x[..., half:] of one 4-D x, as two Slices (older bundles) or one Split (rope's chunk)."""
    sa, sb = a.producer(), b.producer()
    if sa is not None and sa is sb and sa.op_type == "Split" and (a.index(), b.index()) == (0, 1):
        x = sa.inputs[0]
        even = len(sa.inputs) < 2 or sa.inputs[1] is None  # no split sizes: num_outputs equal parts
        ok = _rank(x) == 4 and len(sa.outputs) == 2 and sa.attributes.get_int("axis", 0) in (-1, 3) and even
        return x if ok else None
    if sa is None or sb is None or sa.op_type != "Slice" or sb.op_type != "Slice" or sa.inputs[0] is not sb.inputs[0]:
        return None
    x = sa.inputs[0]
    if _rank(x) != 4 or not isinstance(x.shape[-1], int):
        return None
    half = x.shape[-1] // 2
    starts_a, ends_a, starts_b = _const(sa.inputs[1]), _const(sa.inputs[2]), _const(sb.inputs[1])
    axes = [_const(s.inputs[3]) if len(s.inputs) > 3 else None for s in (sa, sb)]
    if any(ax is None or [int(v) % 4 for v in ax.reshape(-1)] != [3] for ax in axes):
        return None
    if starts_a is None or ends_a is None or starts_b is None or int(starts_a.reshape(-1)[0]) != 0:
        return None
    return x if int(ends_a.reshape(-1)[0]) == half and int(starts_b.reshape(-1)[0]) == half else None


def fuse_rotary(model: ir.Model) -> int:
    """Concat(x1*cos - x2*sin, x2*cos + x1*sin, axis=-1) of x's two halves -> RotaryEmbedding(x, cos, sin) (opset 23)."""
    graph, count = model.graph, 0
    for cat in list(graph):
        if cat.op_type != "Concat" or len(cat.inputs) != 2 or cat.attributes.get_int("axis") not in (-1, 3):
            continue
        sub, add = _prod(cat.inputs[0], "Sub"), _prod(cat.inputs[1], "Add")
        if sub is None or add is None:
            continue
        terms = [_split_mul(v) for v in (*sub.inputs, *add.inputs)]
        if any(t is None for t in terms):
            continue
        (a1, k1, c1, _), (b1, k2, s1, _), (b2, k3, c2, _), (a2, k4, s2, _) = (
            terms[0],
            terms[1],
            *sorted(terms[2:], key=lambda t: t[1] != "Cos"),  # Add's terms in either order
        )
        if (k1, k2, k3, k4) != ("Cos", "Sin", "Cos", "Sin") or c1 is not c2 or s1 is not s2 or a1 is not a2 or b1 is not b2:
            continue
        x = _halves(a1, b1)
        if x is None:
            continue
        graph.opset_imports[""] = max(graph.opset_imports.get("", 0), 23)
        node = ir.node("RotaryEmbedding", [x, c1, s1], {"interleaved": 0})
        graph.insert_before(cat, node)
        node.outputs[0].shape, node.outputs[0].type = cat.outputs[0].shape, cat.outputs[0].type
        cat.outputs[0].replace_all_uses_with(node.outputs[0], replace_graph_outputs=True)
        count += 1
    return count


# --- attention ------------------------------------------------------------------------------------------------


def _unsq(value: ir.Value, axes: list[int]) -> ir.Value | None:
    node = value.producer()
    if node is None or node.op_type != "Unsqueeze":
        return None
    got = _const(node.inputs[1])
    return node.inputs[0] if got is not None and [int(a) for a in got.reshape(-1)] == axes else None


def fuse_attention(model: ir.Model) -> int:
    """export.model.attend's graph -> ONNX Attention (opset 23) on q (B, Hq, Sq, hd), k/v (B, Hkv, Sk, hd)."""
    graph, count, masks = model.graph, 0, {}
    for out in list(graph):
        if out.op_type != "Reshape" or _rank(out.outputs[0]) != 4:
            continue
        pv = _prod(out.inputs[0], "MatMul")
        sm = pv and _prod(pv.inputs[0], "Softmax")
        v = pv and _unsq(pv.inputs[1], [2])
        if sm is None or v is None or sm.attributes.get_int("axis", -1) not in (-1, 4):
            continue
        scores, mask = sm.inputs[0], None
        where = _prod(scores, "Where")
        if where is not None:  # masked_fill(~allowed, MASKED)
            neg, nott = _scalar(where.inputs[1]), where.inputs[0].producer()  # shared by every layer: not _prod
            nott = nott if nott is not None and nott.op_type == "Not" else None
            mask = nott and _unsq(nott.inputs[0], [1, 2])
            if neg is None or neg > -1e4 or mask is None or _rank(mask) != 3:
                continue
            scores = where.inputs[2]
        div = _prod(scores, "Div")
        qk = div and _prod(div.inputs[0], "MatMul")
        sqrt_d = div and _scalar(div.inputs[1])
        if qk is None or not sqrt_d:
            continue
        q5, kt = _prod(qk.inputs[0], "Reshape"), _prod(qk.inputs[1], "Transpose")
        k = kt and _unsq(kt.inputs[0], [2])
        if q5 is None or k is None or list(kt.attributes.get_ints("perm", [])) != [0, 1, 2, 4, 3]:
            continue
        q = q5.inputs[0]
        if _rank(q) != 4 or _rank(k) != 4 or _rank(v) != 4:
            continue
        graph.opset_imports[""] = max(graph.opset_imports.get("", 0), 23)
        inputs = [q, k, v]
        if mask is not None:  # (B, Sq, Sk) -> (B, 1, Sq, Sk), once per mask: every layer and step shares it
            if mask not in masks:
                axis = _initializer(graph, "fusions.axis_1", np.array([1], np.int64))
                node = ir.node("Unsqueeze", [mask, axis])
                graph.insert_before(out, node)
                masks[mask] = node.outputs[0]
            inputs.append(masks[mask])
        node = ir.node("Attention", inputs, {"scale": 1.0 / sqrt_d})
        graph.insert_before(out, node)
        node.outputs[0].shape, node.outputs[0].type = out.outputs[0].shape, out.outputs[0].type
        out.outputs[0].replace_all_uses_with(node.outputs[0], replace_graph_outputs=True)
        count += 1
    return count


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
        gamma = _const(node.inputs[slot]) if slot is not None and len(node.inputs) > slot else None
        if gamma is None or gamma.ndim == 1 or gamma.size != gamma.shape[-1]:
            continue
        node.replace_input_with(slot, _initializer(model.graph, f"{node.inputs[slot].name}.1d", gamma.reshape(-1).astype(np.float32)))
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
