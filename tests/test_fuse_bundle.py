"""`kinrt-edge fuse-bundle`: an unfused bundle's own graphs rewritten into the exporter's fused kernels, checked
against the graphs they replace, the merged expert graph rebuilt; refused where there is nothing to fuse."""

from __future__ import annotations

import shutil

import onnx
import pytest
from typer.testing import CliRunner

from export.fuse_bundle import fuse_bundle
from export.quantize import quantize_bundle
from kinrt_edge.cli import app
from kinrt_edge.core.errors import ExportError
from kinrt_edge.runtime.bundle import load_bundle
from kinrt_edge.runtime.policy import Policy


def _ops(bundle, file) -> list[str]:
    return [n.op_type for n in onnx.load(str(bundle / file), load_external_data=False).graph.node]


def test_an_unfused_bundle_gets_the_fused_graphs_and_keeps_its_contract(tiny_bundle_unfused, tmp_path):
    bundle = tmp_path / "b"
    shutil.copytree(tiny_bundle_unfused, bundle)
    before = load_bundle(bundle)
    result = CliRunner().invoke(app, ["fuse-bundle", str(bundle)])
    assert result.exit_code == 0, result.output
    after = load_bundle(bundle)  # verify=True: every file listed and hashed
    record = after.parity["fused_against_previous_graphs"]
    assert 0 < max(record["prefix_max_abs_diff"], *record["expert_max_abs_diff"]) <= 1e-4  # other kernels, same function
    assert record["delays"] == [0, before.rtc["max_delay"]] and len(record["expert_max_abs_diff"]) == 4
    assert after.contract_digest() == before.contract_digest() and after.experts == before.experts
    for file in ("prefix.onnx", "expert_0.onnx"):
        ops = _ops(bundle, file)
        assert {"Attention", "RotaryEmbedding"} <= set(ops) and len(ops) < len(_ops(tiny_bundle_unfused, file)), file
    last_if = onnx.load(str(bundle / "experts.onnx"), load_external_data=False).graph.node[-1]
    branch = next(a.g for a in last_if.attribute if a.name == "then_branch")
    assert "Attention" in {n.op_type for n in branch.node}  # the merged graph rebuilt from the fused expert graphs
    assert after.parity["merged_experts_max_abs_diff"] <= 1e-5
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folder left
    assert Policy.load(bundle).merged is not None


def test_a_fused_or_quantized_bundle_is_refused_and_left_as_it_was(tiny_bundle, tmp_path):
    bundle = tmp_path / "b"
    shutil.copytree(tiny_bundle, bundle)
    with pytest.raises(ExportError, match="nothing to fuse"):
        fuse_bundle(bundle)
    assert load_bundle(bundle).files == load_bundle(tiny_bundle).files
    quantize_bundle(tiny_bundle, tmp_path / "q", method="int8-weights", max_err_pct_range=float("inf"), min_router_agreement=0.0)
    with pytest.raises(ExportError, match=r"is quantized \(int8-weights\); fuse the fp32 bundle it came from"):
        fuse_bundle(tmp_path / "q")
