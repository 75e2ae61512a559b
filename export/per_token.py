"""Int8 matrix products with one activation scale per token (row), exact on CPUs without VNNI.

ORT's dynamic quantizer (DynamicQuantizeMatMul) gives a whole activation matrix one scale (with 7-bit weights, the
exporter's choice so that AVX2 does not saturate). In the shipped bundle's prefix that costs 5.0 % of the action range on its frames; one scale per row
and 8-bit weights, 1.7 % (BENCHMARKS.md, "Per-token int8"). ORT's integer products take only a scalar zero point for the
activations, so the rows are quantized symmetrically and the graph does the scaling around the integer product:

    s   = max|x| over the row / 127                         (per token)
    u   = QuantizeLinear(x, s, 128, axis = rows)             uint8: round(x / s) + 128 in one pass
    y   = MatMulIntegerToFloat(u, W_u8, zero points 128, scales 1 and s_w) * s

QuantizeLinear takes one scale per row only along an axis of a matrix, so x is seen as (rows, K) (its shape is
static in the exported graphs); products that read the same x (Q, K and V; gate and up) share its quantization.

Weights are int8 per output column (s_w = max|W| / 127), stored as uint8 with zero point 128. Both sides unsigned:
ORT's u8 x u8 product is exact with full 8-bit weights on AVX2 (every byte at +-127 in tests/test_per_token.py), where
its u8 x s8 kernels add pairs of products in saturating int16 (why the dynamic method keeps 7-bit weights) and its
s8 x s8 product, exact too, is slower than fp32. This is the stored form only: where u8 x s8 is exact (VNNI, AMX)
the runtime rewrites the loaded graph to int8 weights, zero point 0, before its session is made
(kinrt_edge/runtime/kernel_forms.py): bit-identical, and faster there (``python -m studies integer_kernels``).
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import helper, numpy_helper

from export.large_graphs import drop_unused_initializers, value_shapes
from kinrt_edge.core.errors import ExportError

LEVELS = 127  # symmetric int8: -127..127 on both sides
ZERO_POINT = 128


def _weight_u8(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """fp32 weight (K, N) -> (uint8 weight with zero point 128, per-column scale (N,))."""
    scale = np.abs(w).max(axis=0) / LEVELS
    scale[scale == 0] = 1.0
    q = np.clip(np.round(w / scale), -LEVELS, LEVELS).astype(np.int16) + ZERO_POINT
    return q.astype(np.uint8), scale.astype(np.float32)


def quantize_per_token(model: onnx.ModelProto, excluded: list[str]) -> onnx.ModelProto:
    """Every MatMul with an initializer weight, but those named in ``excluded``, as the per-token integer product
    (in place; returns the model). A weight read by several MatMuls is quantized once."""
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    shared = {
        "levels": np.array(LEVELS, np.float32),
        "zero_point": np.array(ZERO_POINT, np.uint8),
        "axes": np.array([-1], np.int64),
        "one": np.array(1.0, np.float32),
        "tiny": np.array(1e-30, np.float32),  # an all-zero row gets a scale, not a division by 0
        "flat": np.array([-1], np.int64),
    }
    names = {key: f"per_token.{key}" for key in shared}
    g.initializer.extend(numpy_helper.from_array(value, names[key]) for key, value in shared.items())
    opset = next(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))
    if not any(o.domain == "com.microsoft" for o in model.opset_import):
        model.opset_import.append(helper.make_opsetid("com.microsoft", 1))

    def reduce_max(x: str, y: str) -> onnx.NodeProto:  # axes became an input in opset 18
        if opset >= 18:
            return helper.make_node("ReduceMax", [x, names["axes"]], [y], keepdims=1)
        return helper.make_node("ReduceMax", [x], [y], axes=[-1], keepdims=1)

    shapes = value_shapes(model)

    def constant(value: np.ndarray, name: str) -> str:
        g.initializer.append(numpy_helper.from_array(value, name))
        return name

    def quantize_rows(x: str) -> tuple[list[onnx.NodeProto], str, str]:
        """Nodes that quantize x per row: (nodes, x as uint8 (rows, K), row scales (rows, 1))."""
        shape = shapes.get(x)
        if not shape or 0 in shape:
            raise ExportError(f"int8-tokens needs static activation shapes; {x!r} has shape {shape}: export with fixed input sizes")
        rows, p = int(np.prod(shape[:-1])), f"{x}.per_token"
        matrix = x
        nodes = []
        if len(shape) != 2:
            nodes.append(
                helper.make_node("Reshape", [x, constant(np.array([rows, shape[-1]], np.int64), f"{p}.matrix_shape")], [f"{p}.matrix"])
            )
            matrix = f"{p}.matrix"
        nodes += [
            helper.make_node("Abs", [matrix], [f"{p}.abs"]),
            reduce_max(f"{p}.abs", f"{p}.max"),
            helper.make_node("Max", [f"{p}.max", names["tiny"]], [f"{p}.max_"]),
            helper.make_node("Div", [f"{p}.max_", names["levels"]], [f"{p}.scale"]),
            helper.make_node("Reshape", [f"{p}.scale", names["flat"]], [f"{p}.scale_rows"]),
            helper.make_node(
                "QuantizeLinear",
                [matrix, f"{p}.scale_rows", constant(np.full(rows, ZERO_POINT, np.uint8), f"{p}.zero_points")],
                [f"{p}.u8"],
                axis=0,
            ),
        ]
        return nodes, f"{p}.u8", f"{p}.scale"

    quantized: dict[str, tuple[str, str]] = {}
    rows_of: dict[str, tuple[str, str]] = {}
    nodes = []
    for node in g.node:
        if node.op_type != "MatMul" or node.input[1] not in inits or node.name in excluded:
            nodes.append(node)
            continue
        w = node.input[1]
        if w not in quantized:
            q, scale = _weight_u8(numpy_helper.to_array(inits[w]).astype(np.float32))
            quantized[w] = (f"{w}.u8", f"{w}.scale")
            g.initializer.extend([numpy_helper.from_array(q, quantized[w][0]), numpy_helper.from_array(scale, quantized[w][1])])
        w_u8, w_scale = quantized[w]
        x, y = node.input[0], node.output[0]
        if x not in rows_of:
            quantize, u8, scale = quantize_rows(x)
            nodes += quantize
            rows_of[x] = (u8, scale)
        u8, scale = rows_of[x]
        p = f"{node.name or y}.per_token"
        shape = shapes[x][:-1] + [int(inits[w].dims[-1])]
        product = y if len(shape) == 2 else f"{p}.rows_out"
        nodes += [
            # the integer product and the weights' column scale in one kernel (faster than MatMulInteger, Cast, Mul)
            helper.make_node(
                "MatMulIntegerToFloat",
                [u8, w_u8, names["one"], w_scale, names["zero_point"], names["zero_point"]],
                [f"{p}.column_scaled"],
                domain="com.microsoft",
            ),
            helper.make_node("Mul", [f"{p}.column_scaled", scale], [product], name=node.name),
        ]
        if product != y:
            nodes.append(helper.make_node("Reshape", [product, constant(np.array(shape, np.int64), f"{p}.shape")], [y]))
    del g.node[:]
    g.node.extend(nodes)
    drop_unused_initializers(g, {i for n in g.node for i in n.input})  # the fp32 weights now quantized
    return model
