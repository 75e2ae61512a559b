"""Large graphs: shapes inferred without serializing the weights, initializers dropped without copying the rest."""

from __future__ import annotations

import onnx
from onnx import shape_inference

from export.large_graphs import drop_unused_initializers, value_shapes


def test_the_shapes_are_those_onnx_infers(tiny_bundle):
    for name in ("prefix.onnx", "expert_0.onnx"):
        model = onnx.load(str(tiny_bundle / name))
        weights = {t.name for t in model.graph.initializer}
        inferred = shape_inference.infer_shapes(model)
        expected = {
            v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
            for v in [*inferred.graph.input, *inferred.graph.value_info]
            if v.name not in weights
        }
        found = value_shapes(model)
        assert len(expected) > 100 and {k: found.get(k) for k in expected} == expected, name
        assert all(found[t.name] == list(t.dims) for t in model.graph.initializer if t.name in found)
        assert len(model.graph.initializer) == len(weights)  # the model itself is left as it was


def test_unused_initializers_are_dropped_in_place(tiny_bundle):
    model = onnx.load(str(tiny_bundle / "prefix.onnx"))
    g = model.graph
    names = [t.name for t in g.initializer]
    first = g.initializer[0]  # a reference held across the deletion stays valid
    kept = set(names[::3])
    drop_unused_initializers(g, kept | {"not an initializer"})
    assert [t.name for t in g.initializer] == [n for n in names if n in kept]  # in their order
    assert first.name == names[0]
