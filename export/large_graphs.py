"""Helpers for graphs too large to serialize or copy whole (a full-size prefix graph is 11.7 GB of weights).

Protobuf caps a serialized message at 2 GB, and a repeated field's `extend` copies every message into it: keeping
the used initializers by `del g.initializer[:]; g.initializer.extend(kept)` holds the weights twice (a full-size
quantization was killed at 24.3 GB by that).
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import helper, shape_inference

FLOATS = {onnx.TensorProto.FLOAT, onnx.TensorProto.FLOAT16, onnx.TensorProto.BFLOAT16, onnx.TensorProto.DOUBLE}


def value_shapes(model: onnx.ModelProto) -> dict[str, list[int]]:
    """name -> dims (0 where unknown) of the graph's inputs and of every value shape inference finds.

    Shape inference serializes the model, which protobuf caps at 2 GB (a full-size prefix is 11.7 GB), so it runs on
    a copy that declares the float weights as inputs instead of carrying them: only integer initializers (shapes,
    axes, indices) can decide an inferred shape."""
    g = model.graph
    weights = [t for t in g.initializer if t.data_type in FLOATS and np.prod(t.dims) > 1]
    declared = {t.name for t in weights}
    graph = helper.make_graph(
        g.node,
        g.name,
        [*g.input, *(helper.make_tensor_value_info(t.name, t.data_type, list(t.dims)) for t in weights)],
        g.output,
        [t for t in g.initializer if t.name not in declared],
        value_info=g.value_info,  # the exporter's own shapes, where inference knows no contrib op
    )
    light = helper.make_model(graph, opset_imports=model.opset_import, ir_version=model.ir_version)
    inferred = shape_inference.infer_shapes(light)
    return {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim] for v in [*inferred.graph.input, *inferred.graph.value_info]}


def drop_unused_initializers(graph: onnx.GraphProto, used: set[str]) -> None:
    """Delete, in place and without copying the rest, every initializer whose name is not in ``used``."""
    for i in reversed(range(len(graph.initializer))):
        if graph.initializer[i].name not in used:
            del graph.initializer[i]
