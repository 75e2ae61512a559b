"""The closed-loop gate (`python -m studies paired_gate`): McNemar's exact test on episodes paired by seed,
and a real run of two bundles in the sim through spawned workers."""

from __future__ import annotations

import json
import shutil

import pytest

from studies.paired_gate import ALPHA, main, mcnemar_exact, pair


@pytest.mark.parametrize(
    "b, c, p",
    [
        (0, 0, 1.0),
        (5, 5, 1.0),
        (10, 0, 2 / 1024),  # ten discordant pairs, all one way
        (1, 6, 0.125),  # scipy.stats.binomtest(1, 7).pvalue
        (6, 1, 0.125),  # symmetric
        (3, 9, 0.146),  # scipy.stats.binomtest(3, 12).pvalue = 0.14599609375
    ],
)
def test_mcnemar_exact(b, c, p):
    assert mcnemar_exact(b, c) == pytest.approx(p, abs=5e-4)


def episodes(task, outcomes, seed=100):
    return [{"task": task, "seed": seed + i, "success": ok} for i, ok in enumerate(outcomes)]


def test_pairing_counts_only_discordant_episodes():
    ref = episodes("pick_box", [1, 1, 1, 0, 0, 1]) + episodes("pull_bottle", [1] * 10)
    var = episodes("pick_box", [1, 0, 1, 0, 1, 1]) + episodes("pull_bottle", [0] * 10)
    report = pair(ref, var)
    box, bottle, overall = report["tasks"]["pick_box"], report["tasks"]["pull_bottle"], report["overall"]
    assert (box["reference_successes"], box["variant_successes"], box["reference_only"], box["variant_only"]) == (4, 4, 1, 1)
    assert box["p_value"] == 1.0
    assert (bottle["reference_only"], bottle["variant_only"], bottle["p_value"]) == (10, 0, 2 / 1024)
    assert overall["episodes"] == 16 and (overall["reference_only"], overall["variant_only"]) == (11, 1)
    assert overall["p_value"] < ALPHA and report["within_noise"] is False


def test_a_loss_on_one_task_fails_the_gate_even_when_the_total_is_within_noise():
    ref = episodes("pick_box", [1] * 8) + episodes("pull_bottle", [0] * 6)
    var = episodes("pick_box", [0] * 8) + episodes("pull_bottle", [1] * 6)
    report = pair(ref, var)
    assert report["overall"]["p_value"] > 0.5  # 8 against 6
    assert report["tasks"]["pick_box"]["p_value"] == 2 / 256 < report["task_alpha"] == ALPHA / 2
    assert report["within_noise"] is False
    var = episodes("pick_box", [1] * 8) + episodes("pull_bottle", [1] * 6)  # only gains: still a difference
    assert pair(ref, var)["within_noise"] is False
    assert pair(ref, ref)["within_noise"] is True


def test_unpaired_episodes_are_an_error():
    with pytest.raises(ValueError, match="did not play the same episodes"):
        pair(episodes("pick_box", [1, 1]), episodes("pick_box", [1, 1], seed=101))


def test_a_bundle_against_its_copy_passes_in_the_sim(tiny_bundle, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(tiny_bundle, copy)
    out = tmp_path / "gate.json"
    args = [str(tiny_bundle), str(copy), "--task", "press_button,pick_box", "--episodes", "2", "--max-steps", "6"]
    status = main([*args, "--jobs", "2", "--out", str(tmp_path / "runs"), "--json", str(out)])
    report = json.loads(out.read_text())
    assert status == 0 and report["within_noise"]
    assert report["overall"]["episodes"] == 4 and set(report["tasks"]) == {"press_button", "pick_box"}
    # the same graphs on the same seeds: every episode ends the same way
    assert report["overall"]["reference_only"] == report["overall"]["variant_only"] == 0
    summaries = sorted((tmp_path / "runs" / "variant").rglob("*_seed*.json"))
    assert len(summaries) == 4  # each episode's own summary, as run --sim writes it
