"""`kinrt-edge bench` on the tiny preset: it runs every backend, its JSON follows the schema, its
ratios are the quotients of its figures, its FLOP counts match the graphs. No timing asserts."""

from __future__ import annotations

import json

import jsonschema
import pytest
from typer.testing import CliRunner

from kinrt_edge.bench import backend_sources, flops, schema, stats
from kinrt_edge.cli import app
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.runtime import kernel_forms
from kinrt_edge.runtime.bundle import load_bundle


@pytest.fixture(scope="module")
def bench_report(tiny_checkpoint, tiny_bundle, tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("bench")
    args = [
        "bench",
        str(tiny_checkpoint),
        str(tiny_bundle),
        "--threads",
        "1",
        "--iters",
        "3",
        "--warmup",
        "1",
        "--fidelity-samples",
        "6",
        "--work-dir",
        str(out / "work"),
        "--json",
        str(out / "bench.json"),
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    for name in ("torch", "ort", "ort-int8", "sgemm peak", "fidelity", "SafetyLayer.check", "int8-tokens integer products here"):
        assert name in result.output
    return json.loads((out / "bench.json").read_text())


def test_report_follows_the_schema(bench_report):
    schema.validate(bench_report)
    assert set(bench_report["backends"]) == {"torch", "ort", "ort-int8"}
    assert bench_report["settings"]["threads"] == 1
    form = bench_report["machine"]["integer_form"]  # this CPU's, from the probe (kinrt_edge/runtime/kernel_forms.py)
    assert form["form"] == kernel_forms.choose(form["probe"]).form and "probe: u8 x s8 max error" in form["reason"]


def test_schema_rejects_a_broken_report(bench_report):
    broken = json.loads(json.dumps(bench_report))
    del broken["backends"]["ort"]["stages"]["prefix"]
    with pytest.raises(jsonschema.ValidationError):
        schema.validate(broken)
    broken = json.loads(json.dumps(bench_report))
    broken["ratios"]["ort/nonsense"] = {"e2e_p50": 1.0}
    with pytest.raises(jsonschema.ValidationError):
        schema.validate(broken)


def test_ratios_are_quotients_of_the_reported_figures(bench_report):
    b, ratios = bench_report["backends"], bench_report["ratios"]
    assert set(ratios) == {"torch/ort", "torch/ort-int8", "ort/ort-int8"}
    for pair, values in ratios.items():
        slow, fast = pair.split("/")
        assert values["e2e_p50"] == pytest.approx(b[slow]["e2e_ms"]["p50"] / b[fast]["e2e_ms"]["p50"], rel=1e-12)
        for stage in ("prefix", "denoise"):
            assert values[f"{stage}_p50"] == pytest.approx(b[slow]["stages"][stage]["p50"] / b[fast]["stages"][stage]["p50"], rel=1e-12)
    r = bench_report
    assert r["prefix_fraction_of_peak"] == pytest.approx(b["ort"]["prefix_gflops"] / r["sgemm_peak_gflops"], rel=1e-12)
    assert b["ort"]["prefix_gflops"] == pytest.approx(r["model"]["flops"]["prefix"] / b["ort"]["stages"]["prefix"]["p50"] / 1e6, rel=1e-12)
    assert r["rss_mb"]["all_over_one"] == pytest.approx(r["rss_mb"]["all_experts"] / r["rss_mb"]["one_expert"], rel=1e-12)
    assert r["sgemm_peak_gflops"] == max(run["gflops"] for run in r["sgemm_runs"])


def test_latency_figures_are_consistent(bench_report):
    for name, b in bench_report["backends"].items():
        for summary in [b["e2e_ms"], *b["stages"].values()]:
            assert 0 <= summary["min"] <= summary["p50"] <= summary["p95"] <= summary["p99"]
            assert summary["n"] == 3
        for stage, summary in b["stages"].items():  # each round's end to end contains each of its policy stages
            if stage != "safety":  # timed after the inference, on its own
                assert b["e2e_ms"]["p50"] >= summary["p50"], (name, stage)
        steps = bench_report["settings"]["steps"]
        assert b["stages"]["denoise_per_step"]["p50"] == pytest.approx(b["stages"]["denoise"]["p50"] / steps, rel=1e-9)
        assert b["cold_start_ms"] > 0 and b["peak_rss_mb"] > b["probe"]["baseline_rss_mb"]


def test_safety_check_is_timed_on_every_chunk(bench_report):
    """The "safety" stage: SafetyLayer.check on each backend's chunk of every timed round (figures, no speed asserts)."""
    assert "each chunk checked" in bench_report["settings"]["safety"]
    for name, b in bench_report["backends"].items():
        safety = b["stages"]["safety"]
        assert safety["n"] == bench_report["settings"]["iters"] and safety["min"] > 0, name
        assert 0 <= b["safety_rejected"] <= safety["n"]


def test_extrapolation_leaves_the_safety_check_out(bench_report):
    """The end to end excludes the safety check, so the full-depth estimate does too (it does not grow with depth)."""
    from kinrt_edge.bench import runner

    stages = {"prefix": 2.0, "denoise": 4.0, "denoise_per_step": 0.4, "preprocess": 1.0, "safety": 1000.0}
    fake = {"ort": {"stages": {k: {"p50": v} for k, v in stages.items()}}}
    x = runner.extrapolate(fake, bench_report["model"]["config"], 18, 27)
    expected = 2.0 * x["prefix_flop_scale"] + 4.0 * x["denoise_flop_scale"] + 1.0
    assert x["backends"]["ort"]["e2e_ms"] == pytest.approx(expected, rel=1e-12)


def test_fidelity_is_real(bench_report):
    f = bench_report["fidelity"]
    assert f["ort"]["reference"] == "torch" and f["ort-int8"]["reference"] == "ort"
    assert f["ort"]["samples"] == 6 and f["ort"]["router_agreement"] == 1.0
    assert f["ort"]["max_abs_err"] < 1e-4  # the export's fp32 parity, end to end through the runtime
    assert 0 < f["ort-int8"]["max_abs_err"]  # int8 really changed the numbers
    assert f["ort-int8"]["max_abs_err_pct_range"] < 5.0  # close (the export gate holds it to 2 %, tests/test_quantize.py)


def test_memory_one_vs_all_experts(bench_report):
    rss = bench_report["rss_mb"]
    assert rss["all_experts"] > rss["one_expert"] > rss["baseline"]
    assert bench_report["backends"]["ort"]["probe"]["experts_loaded"] == 4


def test_flops_match_the_onnx_graphs(tiny_bundle_unfused):
    """Against the graphs as traced: the fused ones hide attention's products inside `Attention`."""
    m = load_bundle(tiny_bundle_unfused)
    assert flops.prefix_flops(m.config.to_dict()) == onnx_matmul_flops(m.path("prefix.onnx"))
    assert flops.denoise_step_flops(m.config.to_dict()) * m.steps == onnx_matmul_flops(m.path("expert_0.onnx"))


def test_backend_ratios_pair_order():
    fake = {n: {"e2e_ms": {"p50": v}, "stages": {"prefix": {"p50": v / 2}}} for n, v in (("torch", 30.0), ("ort", 10.0), ("ort-int8", 4.0))}
    r = stats.backend_ratios(fake, ["torch", "ort", "ort-int8"])
    assert r == {
        "torch/ort": {"e2e_p50": 3.0, "prefix_p50": 3.0},
        "torch/ort-int8": {"e2e_p50": 7.5, "prefix_p50": 7.5},
        "ort/ort-int8": {"e2e_p50": 2.5, "prefix_p50": 2.5},
    }


def test_torch_backend_needs_the_checkpoint(tiny_bundle, tmp_path):
    with pytest.raises(ConfigError, match="checkpoint"):
        backend_sources.prepare([tiny_bundle], ["torch", "ort"], tmp_path, None, None, 10)
    result = CliRunner().invoke(app, ["bench", str(tiny_bundle), "--backends", "torch"])
    assert result.exit_code == 1 and "checkpoint" in result.output


def test_bench_refuses_a_different_model(tiny_bundle, tmp_path):
    from export.checkpoint import random_checkpoint, save_checkpoint

    other = tmp_path / "other.pt"
    save_checkpoint(random_checkpoint("tiny", 0, state_mode="linear"), other)
    result = CliRunner().invoke(app, ["bench", str(other), str(tiny_bundle), "--backends", "torch,ort", "--no-probes"])
    assert result.exit_code == 1 and "not the same model" in result.output


def onnx_matmul_flops(path) -> int:
    """The same count read from an ONNX graph with shape inference (needs the `onnx` package)."""
    import math

    import numpy as np
    import onnx
    from onnx import shape_inference

    model = shape_inference.infer_shapes(onnx.load(str(path), load_external_data=False))
    g = model.graph
    shapes = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim] for v in [*g.input, *g.value_info, *g.output]}
    shapes.update({t.name: list(t.dims) for t in g.initializer})
    attr = lambda node, name: next((a.i for a in node.attribute if a.name == name), 0)
    total = 0
    for node in g.node:
        if node.op_type == "MatMul":
            a, b = (shapes[n] for n in node.input[:2])
            a, b = ([1, *a] if len(a) == 1 else a), (b if len(b) > 1 else [*b, 1])  # numpy matmul promotion
            batch = math.prod(np.broadcast_shapes(tuple(a[:-2]), tuple(b[:-2])))
            total += 2 * batch * a[-2] * a[-1] * b[-1]
        elif node.op_type == "Gemm":
            a, b = (shapes[n] for n in node.input[:2])
            m, k = a[::-1] if attr(node, "transA") else a
            n = b[0] if attr(node, "transB") else b[1]
            total += 2 * m * k * n
        elif node.op_type == "Conv":
            out, w = shapes[node.output[0]], shapes[node.input[1]]
            total += 2 * math.prod(out) * math.prod(w[1:])  # each output: Cin/groups * kh * kw multiply-adds
    return total


def test_bundle_chunk_times_a_bundle_as_the_robot_runs_it(tiny_bundle, capsys):
    from studies.bundle_chunk import main

    report = main([str(tiny_bundle), "--experts", "1", "--chunks", "2", "--threads", "1"])
    assert len(report["chunks_ms"]) == 2 and all(c["total"] > 0 for c in report["chunks_ms"])
    assert report["peak_rss_gib"] >= report["rss_gib"] > 0 and report["load_s"] > 0
    assert "chunk 1:" in capsys.readouterr().out


@pytest.fixture(scope="module")
def quantized_report(tiny_bundle, tmp_path_factory) -> tuple[dict, object]:
    """`--quantize int8-tokens,int8`: each variant made from the fp32 bundle and timed beside ort in the same rounds."""
    out = tmp_path_factory.mktemp("bench_quantize")
    args = ["bench", str(tiny_bundle), "--backends", "ort", "--quantize", "int8-tokens,int8", "--threads", "1", "--iters", "2"]
    args += ["--warmup", "0", "--fidelity-samples", "2", "--no-probes", "--work-dir", str(out / "work"), "--json", str(out / "q.json")]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "ort-int8-tokens" in result.output
    return json.loads((out / "q.json").read_text()), out / "work"


def test_quantize_times_each_method_beside_fp32(quantized_report, tiny_bundle):
    report, work = quantized_report
    schema.validate(report)
    assert list(report["backends"]) == ["ort", "ort-int8", "ort-int8-tokens"] == report["settings"]["backends"]
    for name, b in report["backends"].items():  # the same rounds: every backend timed once in each
        assert b["e2e_ms"]["n"] == 2 and b["stages"]["prefix"]["n"] == 2, name
    for method in ("int8", "int8-tokens"):
        ratio = report["ratios"][f"ort/ort-{method}"]
        assert ratio["e2e_p50"] > 0
        assert ratio["e2e_p50"] == pytest.approx(
            report["backends"]["ort"]["e2e_ms"]["p50"] / report["backends"][f"ort-{method}"]["e2e_ms"]["p50"]
        )
        assert report["fidelity"][f"ort-{method}"]["reference"] == "ort"
        assert load_bundle(report["backends"][f"ort-{method}"]["path"]).quantization == method
    # a bundle quantized as METHOD is taken as ort-METHOD's source, not made again
    assert backend_sources.classify([work / "int8-tokens"]) == {"int8-tokens": work / "int8-tokens"}
    paths = backend_sources.prepare([tiny_bundle, work / "int8-tokens"], ["ort"], work, None, None, 10, quantize=["ort-int8-tokens"])
    assert paths == {"ort": tiny_bundle, "ort-int8-tokens": work / "int8-tokens"}


def test_quantize_refuses_an_unknown_method_before_any_work(tiny_bundle, tmp_path):
    from kinrt_edge.core.manifest import QUANTIZATIONS

    result = CliRunner().invoke(app, ["bench", str(tiny_bundle), "--quantize", "int8-tokens,int9", "--work-dir", str(tmp_path / "w")])
    assert result.exit_code == 1 and "--quantize: unknown method int9" in result.output
    assert all(method in result.output for method in QUANTIZATIONS)
    assert not (tmp_path / "w").exists()
