"""`python -m studies expert_loading`: RSS of the three ways to load the experts, each in a fresh process, and
every expert's chunk time in its own session against the merged one."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import pytest

from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.manifest import read_manifest, write_manifest
from studies import expert_loading


def test_the_bench_reports_memory_and_speed_of_both_ways(tiny_bundle, tmp_path):
    report = expert_loading.main([str(tiny_bundle), "--threads", "1", "--rounds", "2", "--json", str(tmp_path / "r.json")])
    probes = report["rss"]["probes"]
    assert [probes[k]["experts_loaded"] for k in ("one", "separate", "all")] == [1, 4, 4]
    assert [probes[k]["merged_session"] for k in ("one", "separate", "all")] == [False, False, True]
    assert report["rss"]["over_one"]["one"] == 1.0 and report["rss"]["over_one"]["separate"] > 1.0
    assert len(report["speed"]["merged_over_per_expert"]) == 4 and all(r > 0 for r in report["speed"]["merged_over_per_expert"])
    assert json.loads((tmp_path / "r.json").read_text())["speed"]["mean_ratio"] == report["speed"]["mean_ratio"]


def test_a_bundle_without_a_merged_graph_is_named_with_the_fix(tiny_bundle, tmp_path):
    bundle = tmp_path / "b"
    shutil.copytree(tiny_bundle, bundle)
    (bundle / "experts.onnx").unlink()
    write_manifest(bundle, replace(read_manifest(bundle), merged_experts=None))  # a bundle exported --no-merged-experts
    with pytest.raises(ConfigError, match="no merged expert graph; add one with `kinrt-edge merge-experts"):
        expert_loading.main([str(bundle), "--threads", "1", "--rounds", "1"])
