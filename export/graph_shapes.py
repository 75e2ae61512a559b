"""Static shapes of a graph's values, for graphs of any size."""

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
