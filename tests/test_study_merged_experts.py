"""The one-session-for-all-experts study (`python -m studies optimizations BUNDLE --only merged_experts`) on the tiny bundle exported `--no-fuse`:
every merged form computes each expert graph's actions for its expert index, and the report holds the RSS and
latency figures BENCHMARKS.md quotes. No timing or memory verdicts: they depend on the machine and the widths."""

from __future__ import annotations

import pytest

from kinrt_edge.runtime.bundle import load_bundle
from studies.optimizations import OPT_IN, STUDIES, run_studies
from studies.optimizations.merged_experts_study import MERGED_FORMS, NO_PREPACK, PARITY_TOLERANCE, build_merged, variants

THREADS = 2
ROUNDS = 2
TIMED = [f"{form}{sfx}" for form in MERGED_FORMS for sfx in ("", NO_PREPACK)]


@pytest.fixture(scope="module")
def merged(tiny_bundle_unfused) -> dict:
    """The study once (its 12 RSS subprocesses dominate: ~35 s on 2 cores)."""
    before = sorted(p.name for p in tiny_bundle_unfused.iterdir())
    report = run_studies(tiny_bundle_unfused, ["merged_experts"], threads=THREADS, rounds=ROUNDS)
    assert sorted(p.name for p in tiny_bundle_unfused.iterdir()) == before, "the study wrote into the bundle"
    load_bundle(tiny_bundle_unfused, verify=True)  # and altered no file
    return report["studies"]["merged_experts"]


def test_opt_in_only():
    assert "merged_experts" in OPT_IN and "merged_experts" not in STUDIES  # a full run does not take it


def test_returns_its_documented_keys(merged):
    assert set(merged) == {
        "forms",
        "parity_max_abs_diff",
        "expert_spread",
        "if_nodes",
        "rss",
        "rss_over_default_one",
        "graph_bytes",
        "ms",
        "ratio_vs_per-expert e0",
        "ratio_vs_per_expert",
    }


def test_every_form_matches_each_expert_graph(merged, tiny_bundle_unfused):
    """For each expert index the merged graph gives expert_k.onnx's actions, and the index does choose."""
    m = load_bundle(tiny_bundle_unfused, verify=False)
    assert merged["forms"] == list(MERGED_FORMS)
    for form in MERGED_FORMS:
        assert 0.0 <= merged["parity_max_abs_diff"][form] <= PARITY_TOLERANCE, form
        assert merged["expert_spread"][form] > 1e-3, f"{form}: every expert index gives the same actions"
    n, calls = m.num_experts, m.config.depth * m.steps  # flat chain: one If per expert; nested: N - 1; site: per FFN call
    assert merged["if_nodes"] == {"select": n - 1, "loop": n, "site": n * calls, "split": n * calls, "site-nested": (n - 1) * calls}
    assert all(size > 0 for size in merged["graph_bytes"].values())


def test_rss_figures(merged):
    rss, one = merged["rss"], merged["rss"]["default one"]["peak_rss_mb"]
    assert list(rss) == list(variants())
    for variant, probe in rss.items():
        assert probe["peak_rss_mb"] > 0 and len(probe["expert_run_ms"]) in (2, 8), variant  # every expert run twice
        assert all(t > 0 for t in probe["expert_run_ms"]) and probe["session_create_ms"] > 0
        assert merged["rss_over_default_one"][variant] == pytest.approx(probe["peak_rss_mb"] / one, rel=1e-12)
    assert rss["default all"]["peak_rss_mb"] > one  # three more sessions cost memory
    assert len(rss["default one"]["expert_run_ms"]) == 2 and len(rss["loop"]["expert_run_ms"]) == 8


def test_latency_figures_are_the_p50_ratios(merged):
    timed = ["per-expert e0", "per-expert e1", *(f"{v} e{k}" for k in (0, 1) for v in TIMED)]
    assert list(merged["ms"]) == list(merged["ratio_vs_per-expert e0"]) == timed
    p50 = {name: s["p50"] for name, s in merged["ms"].items()}
    assert all(s["n"] == ROUNDS and 0 < s["min"] <= s["p50"] for s in merged["ms"].values())
    assert list(merged["ratio_vs_per_expert"]) == TIMED
    for variant, ratio in merged["ratio_vs_per_expert"].items():  # the merged graph vs the same expert's own graph
        expected = (p50[f"{variant} e0"] / p50["per-expert e0"] + p50[f"{variant} e1"] / p50["per-expert e1"]) / 2
        assert ratio == pytest.approx(expected, rel=1e-12), variant


def test_unknown_form_is_refused(tiny_bundle_unfused, tmp_path):
    with pytest.raises(ValueError, match="unknown form 'nope'"):
        build_merged(tiny_bundle_unfused, "nope", tmp_path)
