"""The kernel-fusion study (`python -m studies optimizations BUNDLE --only fusions`) on the tiny bundle exported unfused
(`--no-fuse`): every variant it times computes the bundle's actions, the rewrites fire once per norm, rotary and attention the graph holds, and a
near-miss pattern is left alone. No timing verdicts: which variant is faster depends on the machine."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnx_ir as ir
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper
from onnx_ir.passes import common as common_passes

from kinrt_edge.runtime.bundle import load_bundle
from studies.optimizations import OPT_IN, STUDIES, check_names, run_studies
from studies.optimizations.__main__ import print_result
from studies.optimizations.fusions_study import PARITY_TOLERANCE, REWRITES, fuse_rmsnorm

THREADS = 2


@pytest.fixture(scope="module")
def fusions(tiny_bundle_unfused) -> dict:
    """The study once, one timed round (~30 s on 2 busy cores: ORT's optimizer and ~20 sessions per graph)."""
    before = {p.name: p.stat().st_mtime_ns for p in tiny_bundle_unfused.iterdir()}
    report = run_studies(tiny_bundle_unfused, ["fusions"], threads=THREADS, rounds=1)
    assert {p.name: p.stat().st_mtime_ns for p in tiny_bundle_unfused.iterdir()} == before, "the study wrote into the bundle"
    json.dumps(report, allow_nan=False)  # --json writes it as is
    return report["studies"]["fusions"]


def test_opt_in_only():
    assert "fusions" in OPT_IN and "fusions" not in STUDIES  # a full run does not take it
    assert check_names(["fusions", "threads"]) == ["fusions", "threads"]


@pytest.mark.parametrize("graph", ["prefix", "expert"])
def test_every_timed_variant_keeps_parity(fusions, graph):
    g = fusions[graph]
    timed = [n for n in g["variants"] if n not in g["rejected"]]
    assert timed[0] == "original" and set(REWRITES) <= set(timed)  # our rewrites must all hold parity
    for n in timed:
        v = g["variants"][n]
        assert 0.0 <= v["max_abs_diff"] <= PARITY_TOLERANCE, (n, v["max_abs_diff"])
    for key in ("threads_1", f"threads_{THREADS}"):
        ms, ratio = g[key]["ms"], g[key]["ratio_vs_original"]
        assert list(ms) == list(ratio) == timed  # the rejected are not timed
        for n in timed:
            assert ms[n]["n"] == 1 and ms[n]["p50"] > 0
            assert ratio[n] == pytest.approx(ms[n]["p50"] / ms["original"]["p50"], rel=1e-12)
    for n, why in g["rejected"].items():
        assert why and not n.startswith(tuple(REWRITES)), n


@pytest.mark.parametrize("graph", ["prefix", "expert"])
def test_op_counts_are_reported(fusions, graph):
    g = fusions[graph]
    original = g["variants"]["original"]
    for n, v in g["variants"].items():
        assert v["nodes"] > 0 and isinstance(v["fused_ops"], dict), n
        if n not in g["rejected"]:
            assert v["kernels"] > 0 and isinstance(v["kernels_fused_ops"], dict), n
    assert g["variants"]["fold+all"]["kernels"] < original["kernels"]  # fewer, larger kernels: the point


def test_rewrites_fire_once_per_pattern(fusions, tiny_bundle_unfused):
    """Per Euler step the expert graph has 2 norms per layer + the final one, 2 rotaries and 1 attention per layer."""
    m = load_bundle(tiny_bundle_unfused, verify=False)
    depth, steps = m.config.depth, m.steps
    v = fusions["expert"]["variants"]
    assert v["rmsnorm"]["matches"] == {"rmsnorm": (2 * depth + 1) * steps}
    assert v["rmsnorm"]["fused_ops"]["SimplifiedLayerNormalization"] == (2 * depth + 1) * steps
    assert v["rmsnorm_onnx23"]["fused_ops"]["RMSNormalization"] == (2 * depth + 1) * steps
    assert v["rotary"]["fused_ops"]["RotaryEmbedding"] == 2 * depth * steps
    assert v["attention"]["fused_ops"]["Attention"] == depth * steps
    # every norm but each step's first follows a residual Add: those become SkipSimplifiedLayerNormalization
    assert v["skip_rmsnorm"]["fused_ops"]["SkipSimplifiedLayerNormalization"] == 2 * depth * steps
    # folded, the adaRMS (1 + scale) Mul goes into the norm's gamma: per norm 6 nodes -> 1 and the Mul; per skip the Add
    fold, folded = v["fold"]["nodes"], v["fold+skip_rmsnorm"]["nodes"]
    assert v["fold"]["matches"]["folded"] > 0  # the Gather chains of the modulation tables went
    assert fold - folded == (2 * depth + 1) * steps * 6 + 2 * depth * steps


def _rms_model(exponent: float) -> onnx.ModelProto:
    """x * 1/sqrt(mean(x^exponent) + eps) * g, as the exporter writes RMSNorm; exponent 2 is the real one."""
    c = lambda name, value: helper.make_tensor(name, TensorProto.FLOAT, [], [value])  # noqa: E731
    nodes = [
        helper.make_node("Pow", ["x", "e"], ["p"]),
        helper.make_node("ReduceMean", ["p", "axes"], ["m"], keepdims=1),
        helper.make_node("Add", ["m", "eps"], ["a"]),
        helper.make_node("Sqrt", ["a"], ["s"]),
        helper.make_node("Reciprocal", ["s"], ["r"]),
        helper.make_node("Mul", ["x", "r"], ["n"]),
        helper.make_node("Mul", ["n", "g"], ["y"]),
    ]
    inits = [c("e", exponent), c("eps", 1e-6), helper.make_tensor("axes", TensorProto.INT64, [1], [-1])]
    inits.append(helper.make_tensor("g", TensorProto.FLOAT, [1, 1, 8], np.linspace(0.5, 1.5, 8, dtype=np.float32)))
    graph = helper.make_graph(
        nodes,
        "rms",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 5, 8])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 5, 8])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)])
    model.ir_version = 10
    return onnx.shape_inference.infer_shapes(model)


@pytest.mark.parametrize(("exponent", "fused"), [(2.0, 1), (3.0, 0)])
def test_rmsnorm_rewrite_matches_only_rmsnorm(exponent, fused):
    model = ir.from_proto(_rms_model(exponent))
    assert fuse_rmsnorm(model) == fused
    common_passes.RemoveUnusedNodesPass()(model)
    proto = ir.to_proto(model)
    ops = [n.op_type for n in proto.graph.node]
    # fused: the norm took the constant gamma too, one node; a near miss (x^3) keeps all seven
    assert ops == (["SimplifiedLayerNormalization"] if fused else ["Pow", "ReduceMean", "Add", "Sqrt", "Reciprocal", "Mul", "Mul"])
    x = np.random.default_rng(0).normal(size=(1, 5, 8)).astype(np.float32)
    run = lambda m: ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]  # noqa: E731
    np.testing.assert_allclose(run(proto), run(_rms_model(exponent)), atol=1e-6)


def test_cli_prints_the_table(fusions, capsys):
    print_result("fusions", fusions)
    out = capsys.readouterr()
    assert json.loads(out.out) == json.loads(json.dumps({"fusions": fusions}))
    assert "fold+all" in out.err and "kernel fusions" in out.err
