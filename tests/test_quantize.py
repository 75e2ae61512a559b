"""The quantized bundle variants (dynamic int8, weight-only int8 and int4): same contract as fp32, real integer
kernels, fidelity recorded and enforced."""

from __future__ import annotations

import re

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from typer.testing import CliRunner

from export.quantize import ACCURACY_LEVEL, WEIGHT_BITS, prepare_for_quantization, quantize_bundle
from kinrt_edge.bench.backend_sources import classify
from kinrt_edge.cli import app
from kinrt_edge.core.errors import ConfigError, ExportError
from kinrt_edge.data.dataset_sources import open_dataset
from kinrt_edge.runtime.bundle import load_bundle
from kinrt_edge.runtime.policy import Policy


@pytest.fixture(scope="module")
def int8_bundle(tiny_bundle, tmp_path_factory):
    """Dynamic int8 of the tiny random model, gate off: its untrained router sits near a tie on some observations, so
    per-tensor int8 activations flip it (87.5 % agreement measured); the gate itself is tested below and on the
    weight-only variants, which keep it."""
    out = tmp_path_factory.mktemp("int8") / "tiny-int8"
    quantize_bundle(tiny_bundle, out, max_err_pct_range=float("inf"), min_router_agreement=0.0)
    return out


def test_export_command_writes_the_quantized_variant(tiny_checkpoint, tmp_path):
    out = tmp_path / "q"
    args = ["export", str(tiny_checkpoint), "-o", str(out), "--quantize", "int8-weights", "--steps", "2", "--parity-samples", "1"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "int8-weights vs fp32" in result.output
    m = load_bundle(out)
    assert m.quantization == "int8-weights" and m.steps == 2 and m.fidelity["samples"] == 16
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # the fp32 intermediate is gone
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 1 and "already exists" in again.output


def test_int8_bundle_keeps_the_contract(int8_bundle, tiny_bundle):
    q, f = load_bundle(int8_bundle), load_bundle(tiny_bundle)  # verify=True: every sha256 checks out
    assert q.quantization == "int8" and f.quantization is None
    assert [g.inputs for g in q.experts] == [g.inputs for g in f.experts]
    assert q.prefix.outputs == f.prefix.outputs
    assert q.files["prefix.data"].bytes < 0.75 * f.files["prefix.data"].bytes  # embeddings stay fp32
    assert q.weight_sharing["shared_tensors"] > 0  # the shared FFN halves stay shared in int8
    # the variant's own merged graph, of its int8 expert graphs, checked against them
    assert q.merged_experts.inputs == f.merged_experts.inputs and q.parity["merged_experts_max_abs_diff"] <= 1e-5
    fid = q.fidelity  # recorded whatever it is (the gate is off for this fixture)
    assert fid["reference"] == "fp32 bundle" and fid["samples"] == 16
    assert fid["max_abs_err_pct_range"] > 0 and 0.0 <= fid["router_agreement"] <= 1.0


def test_int8_graphs_use_integer_kernels(int8_bundle):
    m = load_bundle(int8_bundle)
    for name in ("prefix.onnx", "expert_0.onnx"):
        ops = {n.op_type for n in onnx.load(str(m.path(name)), load_external_data=False).graph.node}
        assert {"DynamicQuantizeLinear", "MatMulInteger"} <= ops, (name, ops)


def test_int8_policy_runs_close_to_fp32(int8_bundle, tiny_bundle):
    q, f = Policy.load(int8_bundle), Policy.load(tiny_bundle)
    rng = np.random.default_rng(5)
    images = {name: rng.integers(0, 256, (60, 80, 3), dtype=np.uint8) for name in f.manifest.camera_names}
    state = f.state_stats.mean.astype(np.float32)
    a, b = q.infer(images, "pick box", state, seed=3, expert=1), f.infer(images, "pick box", state, seed=3, expert=1)
    err = np.abs(a.normalized_actions - b.normalized_actions).max()
    assert 0 < err < 0.1  # changed by int8, within 5 % of the normalized range [-1, 1] (measured 4.2e-2)


def test_prepare_rewrites_are_exact(tiny_bundle, tmp_path):
    m = load_bundle(tiny_bundle)
    src = m.path("expert_2.onnx")
    model = prepare_for_quantization(onnx.load(str(src)))
    g = model.graph
    weights = {t.name for t in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    for node in g.node:  # no weight reaches a MatMul through a Transpose or Concat any more
        if node.op_type == "MatMul" and node.input[1] in producer:
            p = producer[node.input[1]]
            assert not (p.op_type in ("Transpose", "Concat") and all(i in weights for i in p.input))
    onnx.save(model, str(tmp_path / "prepared.onnx"), save_as_external_data=True, location="prepared.data")
    rng = np.random.default_rng(0)
    before, after = (ort.InferenceSession(str(p)) for p in (src, tmp_path / "prepared.onnx"))
    feed = {}
    for i in before.get_inputs():
        if i.type == "tensor(int64)":  # the delay: a few actions committed
            feed[i.name] = np.asarray(3, np.int64)
            continue
        feed[i.name] = np.ones(i.shape, bool) if i.type == "tensor(bool)" else rng.standard_normal(i.shape).astype(np.float32)
    np.testing.assert_allclose(after.run(None, feed)[0], before.run(None, feed)[0], atol=1e-5)


def test_refuses_to_quantize_twice(int8_bundle, tmp_path):
    with pytest.raises(ExportError, match="already quantized"):
        quantize_bundle(int8_bundle, tmp_path / "again")


def test_fidelity_gate_fails_cleanly(tiny_bundle, tmp_path):
    out = tmp_path / "strict"
    with pytest.raises(ExportError, match="int8 fidelity too low"):
        quantize_bundle(tiny_bundle, out, fidelity_samples=2, max_err_pct_range=0.0)
    assert not out.exists() and not any(p.name.startswith(".strict") for p in tmp_path.iterdir())


@pytest.mark.parametrize("method", ["int8-weights", "int4"])
def test_weight_only_variants_use_block_quantized_kernels(method, tiny_bundle, tmp_path):
    out = tmp_path / method
    # gate off: int4 misses it on this model (4.2 % of the range), int8-weights passes it (below)
    m = quantize_bundle(tiny_bundle, out, method=method, max_err_pct_range=float("inf"), min_router_agreement=0.0)
    f = load_bundle(tiny_bundle)
    assert load_bundle(out).quantization == m.quantization == method  # verify=True: every sha256 checks out
    assert [g.inputs for g in m.experts] == [g.inputs for g in f.experts] and m.prefix.outputs == f.prefix.outputs
    for name, graph in (("prefix.onnx", "prefix"), ("expert_0.onnx", "expert")):
        nodes = onnx.load(str(m.path(name)), load_external_data=False).graph.node
        nbits = [n for n in nodes if n.op_type == "MatMulNBits"]
        assert nbits, name
        for n in nbits:
            attrs = {a.name: a.i for a in n.attribute if a.type == onnx.AttributeProto.INT}
            assert attrs["bits"] == WEIGHT_BITS[method] and attrs["block_size"] == 32, (name, attrs)
            assert attrs["accuracy_level"] == ACCURACY_LEVEL[graph], (name, attrs)
        if graph == "expert":  # the action in/out projections stay fp32 MatMuls on a constant weight
            weights = {t.name for t in onnx.load(str(m.path(name)), load_external_data=False).graph.initializer}
            assert any(n.op_type == "MatMul" and n.input[1] in weights for n in nodes), name
    smaller = m.files["expert_0.data"].bytes + m.files["experts_shared.data"].bytes
    assert smaller < 0.75 * (f.files["expert_0.data"].bytes + f.files["experts_shared.data"].bytes)
    q, p = Policy.load(out), Policy.load(tiny_bundle)
    assert q.merged is not None and m.parity["merged_experts_max_abs_diff"] <= 1e-5  # MatMulNBits inside If branches too
    rng = np.random.default_rng(2)
    images = {name: rng.integers(0, 256, (60, 80, 3), dtype=np.uint8) for name in p.manifest.camera_names}
    state = p.state_stats.mean.astype(np.float32)
    a, b = q.infer(images, "pick box", state, seed=3, expert=0), p.infer(images, "pick box", state, seed=3, expert=0)
    assert 0 < np.abs(a.normalized_actions - b.normalized_actions).max() < 0.1
    assert classify([out]) == {method: out}  # kinrt-edge bench times it as ort-METHOD, not as fp32


def test_weight_only_int8_passes_the_gate_that_refuses_int4(tiny_bundle, tmp_path):
    m = quantize_bundle(tiny_bundle, tmp_path / "w8", method="int8-weights")  # the gate on: 2 % of the range, 99 %
    assert m.fidelity["max_abs_err_pct_range"] <= 2.0 and m.fidelity["router_agreement"] >= 0.99
    with pytest.raises(
        ExportError, match=r"int4 fidelity too low on synthetic observations: max abs action error [\d.]+ % of the action range"
    ):
        quantize_bundle(tiny_bundle, tmp_path / "w4", method="int4")
    assert not (tmp_path / "w4").exists()


def test_unknown_method_is_refused_before_any_work(tiny_bundle, tmp_path):
    with pytest.raises(ExportError, match="unknown quantization 'int2'; choose one of int8, int8-weights, int4"):
        quantize_bundle(tiny_bundle, tmp_path / "q", method="int2")
    assert not (tmp_path / "q").exists()


def test_the_router_stays_fp32_in_dynamic_int8(int8_bundle, tiny_bundle):
    # ORT's dynamic quantizer rewrites each Gemm (the router's layers) into a MatMul it would quantize under a new name
    fp32_prefix = onnx.load(str(load_bundle(tiny_bundle).path("prefix.onnx")), load_external_data=False)
    router = [n.name for n in fp32_prefix.graph.node if n.op_type == "Gemm"]
    assert router
    nodes = onnx.load(str(load_bundle(int8_bundle).path("prefix.onnx")), load_external_data=False).graph.node
    integer_ops = {"MatMulInteger", "DynamicQuantizeLinear", "MatMulIntegerToFloat", "DynamicQuantizeMatMul"}
    assert any(n.op_type in integer_ops for n in nodes)  # the rest of the prefix is int8
    assert not [n.name for n in nodes if n.op_type in integer_ops and any(n.name.startswith(g) for g in router)]


def test_the_gate_runs_on_dataset_frames_when_given(tiny_bundle, held_out_demos, tmp_path):
    m = quantize_bundle(tiny_bundle, tmp_path / "w8", method="int8-weights", fidelity_samples=4, fidelity_data=held_out_demos)
    f = load_bundle(tmp_path / "w8").fidelity
    assert f == m.fidelity and f["observations"] == "frames of demos" and f["samples"] == 4
    assert f["synthetic"]["samples"] == 4 and f["synthetic"]["seed"] == 1  # recorded beside, not gated
    assert f["max_abs_err_pct_range"] != f["synthetic"]["max_abs_err_pct_range"]  # other inputs, other figures
    with pytest.raises(ExportError, match="int8-weights fidelity too low on frames of .*demos: max abs action error"):
        quantize_bundle(
            tiny_bundle, tmp_path / "strict", method="int8-weights", fidelity_samples=4, fidelity_data=held_out_demos, max_err_pct_range=0.0
        )
    assert not (tmp_path / "strict").exists()


def test_a_dataset_too_small_for_the_gate_is_refused_before_any_work(tiny_bundle, tiny_checkpoint, held_out_demos, tmp_path):
    frames = len(open_dataset(held_out_demos))
    with pytest.raises(ConfigError, match=f"holds {frames} frames, {frames + 1} are wanted; record more episodes"):
        quantize_bundle(tiny_bundle, tmp_path / "q", method="int8-weights", fidelity_samples=frames + 1, fidelity_data=held_out_demos)
    assert not (tmp_path / "q").exists()
    result = CliRunner().invoke(app, ["export", str(tiny_checkpoint), "-o", str(tmp_path / "e"), "--fidelity-data", str(held_out_demos)])
    assert result.exit_code == 2 and "pass --quantize METHOD with it" in " ".join(re.sub(r"[│╭╮╰╯─]", " ", result.output).split())
    assert not (tmp_path / "e").exists()
