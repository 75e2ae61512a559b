"""`kinrt-edge bench` compares against torch at its best: every torch thread policy runs in its own worker
process (libgomp reads OMP_WAIT_POLICY once, at load) in the same rounds, and the torch figures and ratios
are the fastest policy's. Tiny preset, few rounds; no timing asserts (never that one thing is faster)."""

from __future__ import annotations

import json
import os

import jsonschema
import pytest
from typer.testing import CliRunner

from kinrt_edge.bench import runner, schema
from kinrt_edge.bench.torch_variants import TORCH_POLICIES, TorchWorker, parse_policies
from kinrt_edge.cli import app
from kinrt_edge.core.errors import ConfigError, KinRTError

THREADS = min(2, os.cpu_count() or 1)  # 2 where the machine has them, so "single" really differs
ITERS = 2


@pytest.fixture(scope="module")
def policy_report(tiny_checkpoint, tiny_bundle, tmp_path_factory) -> tuple[dict, str]:
    out = tmp_path_factory.mktemp("bench_policies")
    args = ["bench", str(tiny_checkpoint), str(tiny_bundle), "--backends", "torch,ort", "--threads", str(THREADS)]
    args += ["--iters", str(ITERS), "--warmup", "1", "--fidelity-samples", "2", "--no-probes", "--json", str(out / "b.json")]
    # the parent's own settings must not leak into the policies: each states its environment itself
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("OMP_WAIT_POLICY", "ACTIVE")
        mp.setenv("GOMP_SPINCOUNT", "12345")
        result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    return json.loads((out / "b.json").read_text()), result.output


def test_every_policy_has_real_timings(policy_report):
    report, output = policy_report
    schema.validate(report)
    tp = report["torch_policies"]
    assert tp["measured"] == list(TORCH_POLICIES) and set(tp["variants"]) == set(TORCH_POLICIES)
    for name, v in tp["variants"].items():
        assert v["e2e_ms"]["n"] == ITERS and v["e2e_ms"]["min"] > 0, name
        for stage in ("prefix", "denoise", "denoise_per_step"):
            assert v["stages"][stage]["n"] == ITERS and v["stages"][stage]["min"] > 0, (name, stage)
        assert v["e2e_ms"]["p50"] >= v["stages"]["denoise"]["p50"]  # the worker's clock encloses its stages
    assert "torch thread policies" in output and all(name in output for name in TORCH_POLICIES)


def test_verdict_is_against_the_fastest_policy(policy_report):
    report, _ = policy_report
    variants, ort = report["torch_policies"]["variants"], report["backends"]["ort"]
    fastest = min(variants, key=lambda n: variants[n]["e2e_ms"]["p50"])
    assert report["torch_policies"]["best"] == fastest == report["backends"]["torch"]["torch_policy"]
    torch_p50 = min(v["e2e_ms"]["p50"] for v in variants.values())
    assert report["backends"]["torch"]["e2e_ms"]["p50"] == torch_p50
    assert report["ratios"]["torch/ort"]["e2e_p50"] == pytest.approx(torch_p50 / ort["e2e_ms"]["p50"], rel=1e-12)
    for stage in ("prefix", "denoise"):  # per stage: the same (fastest) policy's stages
        expected = variants[fastest]["stages"][stage]["p50"] / ort["stages"][stage]["p50"]
        assert report["ratios"]["torch/ort"][f"{stage}_p50"] == pytest.approx(expected, rel=1e-12)
    for name, v in variants.items():  # each policy's own ratio, listed beside the verdict's
        assert v["ratios"]["torch/ort"]["e2e_p50"] == pytest.approx(v["e2e_ms"]["p50"] / ort["e2e_ms"]["p50"], rel=1e-12), name
        assert v["ratios"]["torch/ort"]["e2e_p50"] >= report["ratios"]["torch/ort"]["e2e_p50"] * (1 - 1e-12)


def test_each_policy_ran_with_its_own_environment(policy_report):
    """What each worker process itself saw, though the parent had OMP_WAIT_POLICY=ACTIVE and GOMP_SPINCOUNT set."""
    report, _ = policy_report
    children = {name: v["child"] for name, v in report["torch_policies"]["variants"].items()}
    assert children["passive"]["omp_wait_policy"] == "PASSIVE"
    assert children["default"]["omp_wait_policy"] is None and children["single"]["omp_wait_policy"] is None
    assert all(c["gomp_spincount"] is None for c in children.values())
    assert children["passive"]["torch_threads"] == THREADS == children["default"]["torch_threads"]
    assert children["single"]["torch_threads"] == 1
    pids = {c["pid"] for c in children.values()}
    assert len(pids) == 3 and os.getpid() not in pids  # three fresh processes, none of them this one
    assert all("gomp" in (c["openmp_library"] or "") for c in children.values())  # the runtime that reads those variables
    assert report["torch_policies"]["variants"]["passive"]["env"] == {"OMP_WAIT_POLICY": "PASSIVE"}


def test_policies_compute_the_same_chunks(policy_report):
    report, _ = policy_report
    for name, v in report["torch_policies"]["variants"].items():
        assert v["max_abs_diff_vs_best"] < 1e-4, name  # same model, observations and noise: only summation order differs
    assert report["fidelity"]["ort"]["reference"] == "torch" and report["fidelity"]["ort"]["max_abs_err"] < 1e-4


def test_schema_wants_the_policies_with_torch(policy_report):
    report, _ = policy_report
    broken = json.loads(json.dumps(report))
    del broken["torch_policies"]
    with pytest.raises(jsonschema.ValidationError):
        schema.validate(broken)
    broken = json.loads(json.dumps(report))
    broken["torch_policies"]["best"] = "spinning"
    with pytest.raises(jsonschema.ValidationError):
        schema.validate(broken)


def test_a_bad_policy_name_is_refused_before_anything_runs(tmp_path):
    work = tmp_path / "work"
    result = CliRunner().invoke(app, ["bench", "--preset", "tiny", "--work-dir", str(work), "--torch-policies", "passive,spin"])
    assert result.exit_code != 0
    assert "'spin'" in result.output and "passive, default, single" in result.output
    assert not work.exists()  # refused before a checkpoint was made
    with pytest.raises(ConfigError, match="at most once"):
        parse_policies("single,single")
    with pytest.raises(ConfigError, match="choose from"):
        parse_policies(",")
    assert parse_policies(None) == TORCH_POLICIES and parse_policies(" single , passive") == ("single", "passive")


def test_one_policy_only(tiny_checkpoint, tiny_bundle):
    spec = runner.BenchSpec(
        paths={"torch": tiny_checkpoint, "ort": tiny_bundle},
        threads=1,
        iters=1,
        warmup=0,
        fidelity_samples=1,
        probes=False,
        safety=False,
        torch_policies=("single",),
    )
    report = runner.run(spec)
    schema.validate(report)
    assert report["torch_policies"]["measured"] == ["single"] and list(report["torch_policies"]["variants"]) == ["single"]
    assert report["backends"]["torch"]["torch_policy"] == "single" and report["settings"]["torch_threads"] == 1


def test_a_worker_that_cannot_load_says_why(tmp_path):
    bad = tmp_path / "broken.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(KinRTError, match=r"torch worker \(passive\).*broken\.pt"):
        TorchWorker("passive", bad, 1, 10)
