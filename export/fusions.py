"""Fewer, larger kernels: the exporter's own fusing rewrites, on graphs as `torch.onnx` traced them.

At demo widths ONNX Runtime is dispatch-bound (about 2,000 small kernels per chunk), so the exporter rewrites what
ORT's own optimizer does not find in these graphs:
  fold_small      what is computed from constants into outputs of at most FOLD_OUTPUT elements: each Euler step's
                  adaRMS scale/shift/gate (the time conditioning, folded per step), never the weights
  fuse_rotary     rotate-half RoPE (split, 4 Mul, Sub, Add, Concat)  ->  ONNX RotaryEmbedding (opset 23)
  fuse_attention  attend()'s grouped form (Reshape to 5D, MatMul, Div, Where, Softmax, MatMul, Reshape)
                  ->  ONNX Attention (opset 23: grouped K/V heads and a boolean mask, not causal)
  fuse_rmsnorm    x * 1/sqrt(mean(x^2) + eps) [* gamma]  ->  SimplifiedLayerNormalization, and a residual Add
                  feeding it  ->  com.microsoft SkipSimplifiedLayerNormalization (whose 4th output is the sum)
  flatten_heads   the expert graphs' attention and rotary on (B, S, heads x hd): their head Reshape/Transpose
                  pairs dropped (export/head_layout.py)

Why ONNX opset-23 ops for rotary and attention rather than com.microsoft ones: the expert's heads share one K/V head
(MQA) and attend non-causally to prefix + chunk; GroupQueryAttention is causal only and MultiHeadAttention needs as
many K/V heads as query heads (an Expand per layer and step); opset-23 Attention takes both as they are, and opset-23
RotaryEmbedding takes the graph's own (B, S, hd/2) cos/sin. ORT's transformer optimizer (no gemma model type) takes
the per-step (1, 1, W) adaRMS scale as a norm's gamma and breaks the graphs (BENCHMARKS.md, "Kernel fusions").
Each rewrite matches only the exact pattern export.model writes and leaves anything else alone; the exporter's
parity check against torch is what proves a rewritten graph.
"""

from __future__ import annotations

import numpy as np
import onnx_ir as ir
import onnxscript.optimizer
from onnx_ir.passes import common as common_passes

from export.head_layout import flatten_heads

MS = "com.microsoft"
FOLD_OUTPUT = 4096  # elements: the time constants (W per step) fold, the weights (W x 2h) do not
# elements: the modulation tables (T, L, 2, 3, W: 1.1 M at full size) are read; a node with a larger input is never
# evaluated, so the full-size matrices are never copied here (a smaller single-use weight may fold into a
# transposed copy of its own size, as ORT would at load)
FOLD_INPUT = 1 << 21


# --- matching helpers -------------------------------------------------------------------------------------------


def constant(value: ir.Value | None) -> np.ndarray | None:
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
    c = constant(value)
    return float(c.reshape(())) if c is not None and c.size == 1 else None


def initializer(graph: ir.Graph, name: str, array: np.ndarray) -> ir.Value:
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
            axes, rank = constant(rm.inputs[1]) if len(rm.inputs) > 1 else None, _rank(x)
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
        ones = initializer(graph, f"fusions.ones_{width}", np.ones(width, np.float32))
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
    g = constant(mul.inputs[1 - uses[0].idx])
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
        initializer(graph, f"{mul.outputs[0].name}.gamma", g.reshape(width).astype(np.float32)),
    )
    mul.outputs[0].replace_all_uses_with(y, replace_graph_outputs=True)


def fold_small(model: ir.Model) -> int:
    """Fold what is computed from constants into outputs of at most FOLD_OUTPUT elements: the per-step adaRMS
    scale/shift/gate (1, 1, W) slices of the modulation tables, which the exporter's 1024-element input limit leaves
    as Gather chains. The FFN's Concat(shared, expert) stays (its output is large, its inputs used at every step):
    the bundle's sharing survives. A single-use input may still fold into an output its own size (onnxscript's rule)."""
    before = len(model.graph)
    onnxscript.optimizer.fold_constants(model, input_size_limit=FOLD_INPUT, output_size_limit=FOLD_OUTPUT)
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
    starts_a, ends_a, starts_b = constant(sa.inputs[1]), constant(sa.inputs[2]), constant(sb.inputs[1])
    axes = [constant(s.inputs[3]) if len(s.inputs) > 3 else None for s in (sa, sb)]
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
    got = constant(node.inputs[1])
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
                axis = initializer(graph, "fusions.axis_1", np.array([1], np.int64))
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


def fuse(model: ir.Model) -> dict[str, int]:
    """Every rewrite above, in place, in the order that lets each match: time constants folded first (the norms then
    take adaRMS's 1 + scale as gamma), rotary before attention (its Concat feeds attention's K), then the heads'
    layout of both, norms last. Returns how many times each fired."""
    counts = {"folded": fold_small(model), "rotary": fuse_rotary(model), "attention": fuse_attention(model)}
    counts["heads_flattened"] = flatten_heads(model)
    counts["rmsnorm"] = fuse_rmsnorm(model, skip=True)
    for cleanup in (common_passes.RemoveUnusedNodesPass(), common_passes.TopologicalSortPass()):
        cleanup(model)
    return counts
