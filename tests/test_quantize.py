"""The int8 bundle variant: same contract as fp32, real int8 kernels, fidelity recorded and enforced."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from typer.testing import CliRunner

from export.quantize import prepare_for_quantization, quantize_bundle
from kinrt_edge.cli import app
from kinrt_edge.core.errors import ExportError
from kinrt_edge.runtime.bundle import load_bundle
from kinrt_edge.runtime.policy import Policy


@pytest.fixture(scope="module")
def int8_bundle(tiny_bundle, tmp_path_factory):
    out = tmp_path_factory.mktemp("int8") / "tiny-int8"
    quantize_bundle(tiny_bundle, out)
    return out


def test_export_command_writes_the_int8_variant(tiny_checkpoint, tmp_path):
    out = tmp_path / "q"
    args = ["export", str(tiny_checkpoint), "-o", str(out), "--quantize", "int8", "--steps", "2", "--parity-samples", "1"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "int8 vs fp32" in result.output
    m = load_bundle(out)
    assert m.quantization == "int8" and m.steps == 2 and m.fidelity["samples"] == 16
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
    fid = q.fidelity
    assert fid["reference"] == "fp32 bundle" and fid["samples"] == 16
    assert fid["max_abs_err_pct_range"] <= 2.0 and fid["router_agreement"] >= 0.9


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
    assert 0 < err < 0.04  # changed by int8, within 2 % of the normalized range [-1, 1]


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
