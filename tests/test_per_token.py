"""int8-tokens: one activation scale per token, 8-bit weights, unsigned integer products that AVX2 computes exactly."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from export.per_token import ZERO_POINT, quantize_per_token
from export.quantize import PER_TOKEN_GRAPHS, quantize_bundle
from kinrt_edge.core.errors import ExportError
from kinrt_edge.runtime.bundle import load_bundle
from kinrt_edge.runtime.policy import Policy


def _matmul_model(w: np.ndarray, shape: list[int], opset: int) -> onnx.ModelProto:
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["x", "w"], ["y"], name="product")],
        "one_product",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
        [numpy_helper.from_array(w, "w")],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])


def _run(model: onnx.ModelProto, x: np.ndarray) -> np.ndarray:
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]


def test_each_row_gets_its_own_scale():
    """Rows 1000x apart: the integer graph equals per-row int8 arithmetic done in float64, and every row keeps its
    relative precision (one scale for the matrix would round the small rows to 0)."""
    rng = np.random.default_rng(0)
    w = rng.standard_normal((64, 48)).astype(np.float32)
    x = (rng.standard_normal((1, 6, 64)) * np.array([1e-3, 1e-2, 1, 10, 100, 1])[None, :, None]).astype(np.float32)
    for opset in (17, 18):  # ReduceMax's axes: attribute before 18, input from 18
        model = quantize_per_token(_matmul_model(w, [1, 6, 64], opset), excluded=[])
        assert {n.op_type for n in model.graph.node} >= {"MatMulIntegerToFloat", "ReduceMax"}
        assert not any(n.op_type == "MatMul" for n in model.graph.node) and not any(t.name == "w" for t in model.graph.initializer)
        y = _run(model, x)
        s_x = np.abs(x).max(-1, keepdims=True) / 127
        s_w = np.abs(w).max(0) / 127
        expected = (np.round(x / s_x).astype(np.float64) @ np.round(w / s_w).astype(np.float64)) * s_x * s_w
        np.testing.assert_allclose(y, expected, rtol=1e-5, atol=1e-6 * np.abs(expected).max())
        exact = x.astype(np.float64) @ w
        per_row = np.abs(y - exact).max(-1) / np.abs(exact).max(-1)
        assert per_row.max() < 0.03, per_row


def test_full_range_bytes_do_not_saturate():
    """Every weight and activation at +-127, where u8 x s8 kernels on AVX2 overflow their int16 pair sums: the
    unsigned product is still exact."""
    rng = np.random.default_rng(1)
    w = (127 * rng.choice([-1.0, 1.0], (256, 32))).astype(np.float32)
    x = (127 * rng.choice([-1.0, 1.0], (1, 8, 256))).astype(np.float32)
    model = quantize_per_token(_matmul_model(w, [1, 8, 256], 18), excluded=[])
    weights = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    assert weights["w.u8"].dtype == np.uint8 and {weights["w.u8"].min(), weights["w.u8"].max()} == {ZERO_POINT - 127, ZERO_POINT + 127}
    np.testing.assert_array_equal(_run(model, x), x @ w)  # integers all the way: bit-exact


def test_excluded_products_stay_fp32():
    w = np.eye(8, dtype=np.float32)
    model = quantize_per_token(_matmul_model(w, [1, 2, 8], 18), excluded=["product"])
    assert [n.op_type for n in model.graph.node] == ["MatMul"]


def test_products_of_one_input_share_its_quantization():
    """Q, K and V read the same x: one row quantization feeds all three, and each equals its product made alone."""
    rng = np.random.default_rng(3)
    ws = [rng.standard_normal((32, n)).astype(np.float32) for n in (16, 8, 8)]
    x = rng.standard_normal((2, 5, 32)).astype(np.float32)
    nodes = [helper.make_node("MatMul", ["x", f"w{i}"], [f"y{i}"], name=f"product{i}") for i in range(3)]
    graph = helper.make_graph(
        nodes,
        "three_products",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [2, 5, 32])],
        [helper.make_tensor_value_info(f"y{i}", TensorProto.FLOAT, None) for i in range(3)],
        [numpy_helper.from_array(w, f"w{i}") for i, w in enumerate(ws)],
    )
    model = quantize_per_token(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), excluded=[])
    ops = [n.op_type for n in model.graph.node]
    assert ops.count("QuantizeLinear") == 1 and ops.count("MatMulIntegerToFloat") == 3
    together = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})
    for w, y in zip(ws, together):
        alone = _run(quantize_per_token(_matmul_model(w, [2, 5, 32], 18), excluded=[]), x)
        assert y.shape == (2, 5, w.shape[1])
        np.testing.assert_array_equal(y, alone)


def test_a_dynamic_activation_shape_is_refused():
    with pytest.raises(ExportError, match="int8-tokens needs static activation shapes; 'x' has shape"):
        quantize_per_token(_matmul_model(np.eye(8, dtype=np.float32), ["batch", 8], 18), excluded=[])


def test_int8_tokens_bundle(tiny_bundle, tmp_path):
    m = quantize_bundle(tiny_bundle, tmp_path / "tokens", method="int8-tokens", max_err_pct_range=float("inf"), min_router_agreement=0.0)
    f = load_bundle(tiny_bundle)
    assert load_bundle(m.root).quantization == "int8-tokens"  # every sha256 checks out
    assert [g.inputs for g in m.experts] == [g.inputs for g in f.experts] and m.prefix.outputs == f.prefix.outputs
    for name, graph in (("prefix.onnx", "prefix"), ("expert_0.onnx", "expert")):
        ops = {n.op_type for n in onnx.load(str(m.path(name)), load_external_data=False).graph.node}
        assert ("MatMulIntegerToFloat" in ops) == (graph in PER_TOKEN_GRAPHS), (name, ops)
        assert "DynamicQuantizeLinear" not in ops  # no per-tensor activation scale anywhere
    assert "per token" in m.quantization_details["activations"]
    q, p = Policy.load(m.root), Policy.load(tiny_bundle)
    rng = np.random.default_rng(2)
    images = {name: rng.integers(0, 256, (60, 80, 3), dtype=np.uint8) for name in p.manifest.camera_names}
    state = p.state_stats.mean.astype(np.float32)
    a, b = q.infer(images, "pick box", state, seed=3, expert=0), p.infer(images, "pick box", state, seed=3, expert=0)
    assert 0 < np.abs(a.normalized_actions - b.normalized_actions).max() < 0.1


def test_the_kernel_study_finds_the_unsigned_product_exact(capsys):
    from studies.optimizations.integer_products import main, study

    report = study(m=8, k=64, n=16, threads=1, rounds=1)
    kernels = report["kernels"]
    assert kernels["u8 x u8"]["max_abs_diff_from_exact"] == kernels["s8 x s8"]["max_abs_diff_from_exact"] == 0
    assert "max_abs_diff_from_exact" in kernels["u8 x s8"]  # exact on VNNI, saturated on AVX2: reported, not assumed
    assert all(len(k["ms"]) == 1 and k["median_ms"] > 0 for k in kernels.values())
    main(["--m", "4", "--k", "32", "--n", "8", "--threads", "1", "--rounds", "1"])
    assert "fp32 / kernel" in capsys.readouterr().out
