"""Attention on (B, S, heads x head dim) tensors: the expert graphs' head Reshape/Transpose pairs dropped.

After export.fusions, every attention of an Euler step still splits its heads out and back in:

    MatMul -> Reshape (B, S, H, hd) -> Transpose (B, H, S, hd) [-> RotaryEmbedding] [-> Concat(prefix K/V, ., axis 2)]
      -> Attention -> Transpose (B, S, H, hd) -> Reshape (B, S, H hd) -> MatMul

ONNX opset-23 Attention and RotaryEmbedding take the 3-D layout themselves (``q_num_heads``/``kv_num_heads``,
``num_heads``), so these are one kernel each with no layout kernels around them: 8 fewer kernels per layer and
step, in graphs that are dispatch-bound at small widths (BENCHMARKS.md). The prefix K/V a layer attends to come in as
(B, Hkv, P, hd): each is flattened to (B, P, Hkv hd) once per graph, outside the steps. The arithmetic is the same
(the exporter's parity check against torch proves each graph). An attention whose tensors are read elsewhere too
(the prefix graph's K/V are its outputs) keeps its layout.
"""

from __future__ import annotations

import numpy as np
import onnx_ir as ir
from onnx_ir.passes import common as common_passes

HEADS_PERM = [0, 2, 1, 3]  # (B, S, H, hd) <-> (B, H, S, hd)


def _constant(value: ir.Value | None) -> np.ndarray | None:
    return None if value is None or value.const_value is None else value.const_value.numpy()


def _default_domain(node: ir.Node | None, op: str) -> bool:
    return node is not None and node.op_type == op and node.domain in ("", "ai.onnx")


def _only_use(value: ir.Value) -> bool:
    return len(value.uses()) == 1 and not value.is_graph_output()


def _heads_split(value: ir.Value) -> tuple[ir.Value, int] | None:
    """Transpose(Reshape(x, (B, S, H, hd)), HEADS_PERM) read only here -> (x of shape (B, S, H hd), H)."""
    transpose = value.producer()
    if not _default_domain(transpose, "Transpose") or list(transpose.attributes.get_ints("perm", [])) != HEADS_PERM:
        return None
    reshape = transpose.inputs[0].producer()
    if not _only_use(value) or not _default_domain(reshape, "Reshape") or not _only_use(transpose.inputs[0]):
        return None
    shape, x = _constant(reshape.inputs[1]), reshape.inputs[0]
    if shape is None or shape.shape != (4,) or x.shape is None or len(x.shape) != 3:
        return None
    heads, head_dim = int(shape[2]), int(shape[3])
    return (x, heads) if heads > 0 and head_dim > 0 and x.shape[-1] == heads * head_dim else None


class _Rewrite:
    def __init__(self, graph: ir.Graph):
        self.graph = graph
        self.flat: dict[ir.Value, ir.Value] = {}  # a layer's prefix K or V (B, Hkv, P, hd) -> (B, P, Hkv hd), made once

    def _flat(self, past: ir.Value) -> ir.Value | None:
        """past (B, Hkv, P, hd) as (B, P, Hkv hd): Transpose + Reshape right after where it is made, once."""
        if past not in self.flat:
            shape = past.shape
            if shape is None or len(shape) != 4 or not all(isinstance(d, int) for d in shape):
                return None
            b, heads, length, head_dim = shape
            target = ir.Value(name=f"{past.name}.flat_shape", const_value=ir.tensor(np.array([b, length, heads * head_dim], np.int64)))
            target.shape, target.type = ir.Shape([3]), ir.TensorType(ir.DataType.INT64)
            self.graph.register_initializer(target)
            transpose = ir.node("Transpose", [past], {"perm": HEADS_PERM})
            reshape = ir.node("Reshape", [transpose.outputs[0], target])
            reshape.outputs[0].shape, reshape.outputs[0].type = ir.Shape([b, length, heads * head_dim]), past.type
            maker = past.producer()
            if maker is None:  # a graph input: first thing in the graph
                self.graph.insert_before(next(iter(self.graph)), [transpose, reshape])
            else:
                self.graph.insert_after(maker, [transpose, reshape])
            self.flat[past] = reshape.outputs[0]
        return self.flat[past]

    def side(self, value: ir.Value, before: ir.Node, new: list) -> tuple[ir.Value, int] | None:
        """Attention's q, k or v (B, H, S, hd) -> the same tensor as (B, S, H hd) and H; the nodes it needs go into
        ``new`` (inserted by the caller only when all three sides match)."""
        node = value.producer()
        if _default_domain(node, "RotaryEmbedding") and _only_use(value) and len(node.inputs) == 3:  # cos, sin given
            split = _heads_split(node.inputs[0])
            if split is None:
                return None
            x, heads = split
            attrs = {"interleaved": node.attributes.get_int("interleaved", 0), "num_heads": heads}
            if node.attributes.get_int("rotary_embedding_dim", 0):
                return None  # partial rotary: not written by export.model
            rotary = ir.node("RotaryEmbedding", [x, node.inputs[1], node.inputs[2]], attrs)
            rotary.outputs[0].shape, rotary.outputs[0].type = x.shape, x.type
            new.append(rotary)
            return rotary.outputs[0], heads
        if _default_domain(node, "Concat") and _only_use(value) and len(node.inputs) == 2 and node.attributes.get_int("axis") in (2, -2):
            past, step = node.inputs
            inner = self.side(step, before, new)
            flat = inner and self._flat(past)
            if inner is None or flat is None:
                return None
            cat = ir.node("Concat", [flat, inner[0]], {"axis": 1})
            new.append(cat)
            return cat.outputs[0], inner[1]
        return _heads_split(value)

    def attention(self, node: ir.Node) -> bool:
        if not _default_domain(node, "Attention") or len(node.outputs) != 1 or not _only_use(node.outputs[0]):
            return False
        merge = node.outputs[0].uses()[0].node
        if not _default_domain(merge, "Transpose") or list(merge.attributes.get_ints("perm", [])) != HEADS_PERM:
            return False
        reshape = merge.outputs[0].uses()[0].node if _only_use(merge.outputs[0]) else None
        target = None if reshape is None or not _default_domain(reshape, "Reshape") else _constant(reshape.inputs[1])
        if target is None or target.shape != (3,):
            return False
        new: list[ir.Node] = []
        sides = [self.side(v, node, new) for v in node.inputs[:3]]
        if any(s is None for s in sides) or sides[1][1] != sides[2][1]:
            return False
        (q, q_heads), (k, kv_heads), (v, _) = sides
        merged = reshape.outputs[0].shape
        if merged is None or q.shape is None or list(merged) != list(q.shape):  # (B, S, heads x hd), as q comes in
            return False
        attrs = {**{a.name: a.value for a in node.attributes.values()}, "q_num_heads": q_heads, "kv_num_heads": kv_heads}
        flat = ir.node("Attention", [q, k, v, *node.inputs[3:]], attrs)
        flat.outputs[0].shape, flat.outputs[0].type = reshape.outputs[0].shape, reshape.outputs[0].type
        self.graph.insert_before(node, [*new, flat])
        reshape.outputs[0].replace_all_uses_with(flat.outputs[0], replace_graph_outputs=True)
        return True


def flatten_heads(model: ir.Model) -> int:
    """Every attention of the pattern above in 3-D layout; returns how many. The old nodes go as unused."""
    common_passes.RemoveUnusedNodesPass()(model)  # what earlier rewrites left behind still reads the layout tensors
    rewrite = _Rewrite(model.graph)
    count = sum(rewrite.attention(node) for node in list(model.graph))
    if count:
        for cleanup in (common_passes.RemoveUnusedNodesPass(), common_passes.TopologicalSortPass()):
            cleanup(model)
    return count
