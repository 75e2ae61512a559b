"""The bench studies (`python -m studies optimizations`) on the tiny bundle: each runs, returns its documented keys,
its quotients are its p50 ratios, and the forms that must compute the same actions do. No timing verdicts:
which variant is faster depends on the machine."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import studies.optimizations as studies
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.runtime.bundle import load_bundle
from studies.optimizations import STUDIES, run_studies
from studies.optimizations.__main__ import main
from studies.optimizations.profile import TOP_OPS
from studies.optimizations.sharing import SHARING_VARIANTS

REPO = Path(__file__).resolve().parent.parent
ROUNDS = 2
THREADS = 2
EQUIVALENT_FORMS = ("saved_model", "ffn", "io_binding", "unrolled")  # max_abs_diff of normalized actions
TOLERANCE = 1e-4

# study -> the keys of its result; a dict value: the keys of each sub-result
DOCUMENTED_KEYS = {
    "spinning": {"what", "ms", "ratio_vs_blocking"},
    "threads": {g: {"ms", f"ratio_vs_{THREADS} threads"} for g in ("prefix", "expert")},
    "opt_level": {g: {"session_create_ms", "ms", "ratio_vs_all"} for g in ("prefix", "expert")},
    "saved_model": {
        "what",
        "session_create_ms_p50_of_3",
        "max_abs_diff",
        "original_bytes",
        "saved_bytes",
        "ms",
        "ratio_vs_optimize at load",
    },
    "ffn": {"what", "max_abs_diff", "ms", "ratio_vs_folded"},
    "unrolled": {"what", "max_abs_diff", "graph_bytes", "ms", "ratio_vs_unrolled"},
    "io_binding": {"what", "max_abs_diff", "ms", "ratio_vs_run()"},
    "sharing": {**{v: {"one", "all", "all_over_one"} for v in SHARING_VARIANTS}, "speed": {"ms", "ratio_vs_default"}},
    "profile": {g: {"run_ms_mean", "kernel_ms_per_run", "nodes_per_run", "share_of_kernel_time"} for g in ("prefix", "expert")},
}
VARIANTS = {  # the variant names of each timed comparison, base first
    "spinning": ["blocking", "spinning"],
    "threads": [f"{THREADS} threads", "1 threads"],
    "opt_level": ["all", "extended", "basic", "disable"],
    "saved_model": ["optimize at load", "load saved"],
    "ffn": ["folded", "separate"],
    "unrolled": ["unrolled", "per-step calls", "per-step, K/V bound once"],
    "io_binding": ["run()", "io binding"],
    "sharing": ["default", "separate+shared+no-prepack"],
}


@pytest.fixture(scope="module")
def report(tiny_bundle, tiny_checkpoint) -> dict:
    """Every study once (the sharing study's ten subprocesses dominate: ~25 s on 2 cores)."""
    before = sorted(p.name for p in tiny_bundle.iterdir())
    started, finished = [], []
    result = run_studies(
        tiny_bundle,
        threads=THREADS,
        rounds=ROUNDS,
        checkpoint=tiny_checkpoint,
        on_start=started.append,
        on_result=lambda name, _: finished.append(name),
    )
    assert started == finished == list(STUDIES)
    assert sorted(p.name for p in tiny_bundle.iterdir()) == before, "a study wrote into the bundle"
    load_bundle(tiny_bundle, verify=True)  # and altered no file
    return result


def comparisons(result: dict) -> list[tuple[dict, dict]]:
    """Every (ms, ratio_vs_*) pair in a study's result, however deep."""
    found = []
    if "ms" in result:
        found.append((result["ms"], next(v for k, v in result.items() if k.startswith("ratio_vs_"))))
    for value in result.values():
        if isinstance(value, dict):
            found += comparisons(value)
    return found


def test_the_docstring_lists_every_study():
    for name in STUDIES:
        assert f"\n    {name} " in studies.__doc__


def test_report_header_and_json(report, tiny_bundle):
    assert report["bundle"] == str(tiny_bundle) and report["threads"] == THREADS and report["rounds"] == ROUNDS
    assert {"cpu", "logical_cpus", "onnxruntime", "date"} <= set(report["machine"])
    assert list(report["studies"]) == list(STUDIES)
    json.dumps(report, allow_nan=False)  # --json writes it as is: no NaN, nothing numpy


@pytest.mark.parametrize("name", list(STUDIES))
def test_study_returns_its_documented_keys(report, name):
    result, keys = report["studies"][name], DOCUMENTED_KEYS[name]
    if isinstance(keys, set):
        assert set(result) == keys
    else:
        assert set(result) == set(keys)
        for part, part_keys in keys.items():
            assert set(result[part]) == part_keys, part


@pytest.mark.parametrize("name", list(VARIANTS))
def test_times_are_positive_and_quotients_are_the_p50_ratios(report, name):
    pairs = comparisons(report["studies"][name])
    assert pairs, f"{name} timed nothing"
    for ms, ratio in pairs:
        assert list(ms) == list(ratio) == VARIANTS[name]
        base = ms[VARIANTS[name][0]]["p50"]
        for variant, summary in ms.items():
            assert summary["n"] == ROUNDS
            assert 0 < summary["min"] <= summary["p50"] <= summary["p99"]
            assert ratio[variant] == pytest.approx(summary["p50"] / base, rel=1e-12)
        assert ratio[VARIANTS[name][0]] == 1.0


@pytest.mark.parametrize("name", EQUIVALENT_FORMS)
def test_equivalent_forms_compute_the_same_actions(report, name):
    err = report["studies"][name]["max_abs_diff"]
    assert 0.0 <= err <= TOLERANCE, f"{name}: the two forms differ by {err} on normalized actions"


def test_session_figures(report, tiny_bundle):
    opt = report["studies"]["opt_level"]
    for graph in ("prefix", "expert"):
        assert list(opt[graph]["session_create_ms"]) == ["disable", "basic", "extended", "all"]
        assert all(t > 0 for t in opt[graph]["session_create_ms"].values())
    saved = report["studies"]["saved_model"]
    assert all(t > 0 for t in saved["session_create_ms_p50_of_3"].values())
    expected = sum((tiny_bundle / f).stat().st_size for f in ("expert_0.onnx", "expert_0.data", "experts_shared.data"))
    assert saved["original_bytes"] == expected and saved["saved_bytes"] > 0


def test_unrolled_sizes(report, tiny_bundle):
    unrolled = report["studies"]["unrolled"]
    m = load_bundle(tiny_bundle, verify=False)
    assert unrolled["what"] == f"denoising, T={m.steps}"
    assert unrolled["graph_bytes"]["unrolled"] == (tiny_bundle / m.experts[0].file).stat().st_size
    assert 0 < unrolled["graph_bytes"]["step"]


def test_sharing_probes(report, tiny_bundle):
    experts = load_bundle(tiny_bundle, verify=False).num_experts
    sharing = report["studies"]["sharing"]
    for variant in SHARING_VARIANTS:
        one, all_ = sharing[variant]["one"], sharing[variant]["all"]
        assert set(one) == set(all_) == {"peak_rss_mb", "expert_run_ms", "shared_tensors"}
        assert len(one["expert_run_ms"]) == 2 and len(all_["expert_run_ms"]) == 2 * experts  # every session run twice
        assert all(t > 0 for t in one["expert_run_ms"] + all_["expert_run_ms"])
        assert 0 < one["peak_rss_mb"] < all_["peak_rss_mb"]  # three more expert sessions cost memory
        assert sharing[variant]["all_over_one"] == pytest.approx(all_["peak_rss_mb"] / one["peak_rss_mb"], rel=1e-12)
        assert (one["shared_tensors"] > 0) == (variant != "default") and one["shared_tensors"] == all_["shared_tensors"]


def test_profile_shares(report):
    for graph, figures in report["studies"]["profile"].items():
        shares = figures["share_of_kernel_time"]
        assert 0 < len(shares) <= TOP_OPS, graph
        assert all(0 < s <= 1 for s in shares.values()) and sum(shares.values()) <= 1 + 1e-9
        assert list(shares.values()) == sorted(shares.values(), reverse=True)
        assert figures["run_ms_mean"] > 0 and figures["kernel_ms_per_run"] > 0 and figures["nodes_per_run"] >= 1


def test_unrolled_without_checkpoint_says_why(tiny_bundle):
    result = run_studies(tiny_bundle, ["unrolled"], threads=THREADS, rounds=1)
    assert list(result["studies"]) == ["unrolled"]
    assert "--checkpoint" in result["studies"]["unrolled"]["skipped"]


def test_unknown_study_is_refused_before_loading(tmp_path):
    missing = tmp_path / "no_bundle"  # never opened: the names are checked first
    with pytest.raises(ConfigError, match=r"unknown studies \['nope'\]; choose from spinning, threads"):
        run_studies(missing, ["threads", "nope"])
    with pytest.raises(ConfigError, match="no study chosen"):
        run_studies(missing, [])


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--only", "threads,nope"], "unknown studies ['nope']"),
        (["--only", " , "], "no study chosen"),
        (["--rounds", "0"], "at least one timed round"),
    ],
)
def test_cli_usage_errors(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exit_info:
        main([str(tmp_path / "no_bundle"), *argv])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_cli_only_runs_the_named_studies_in_order(tiny_bundle, tmp_path, capsys):
    out = tmp_path / "report.json"
    main([str(tiny_bundle), "--only", "io_binding, threads,io_binding", "--rounds", "1", "--json", str(out)])
    written = json.loads(out.read_text())
    assert list(written["studies"]) == ["io_binding", "threads"] and written["rounds"] == 1
    printed = capsys.readouterr()
    assert printed.err.splitlines() == ["--- io_binding", "--- threads"]
    assert '"io_binding": {' in printed.out and '"threads": {' in printed.out


def test_cli_as_a_module(tiny_bundle, tmp_path):
    """The documented command, as BENCHMARKS.md runs it."""
    out = tmp_path / "out.json"
    cmd = [sys.executable, "-m", "studies.optimizations", str(tiny_bundle), "--only", "threads", "--rounds", "1", "--json", str(out)]
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout).keys() == {"threads"}  # each study's result is printed as it finishes
    written = json.loads(out.read_text())
    assert set(written) == {"bundle", "threads", "rounds", "machine", "studies"}
    assert list(written["studies"]) == ["threads"]
    assert written["studies"]["threads"]["expert"]["ms"]["1 threads"]["n"] == 1
