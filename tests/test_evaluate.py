"""`kinrt-edge eval`: the report adds up, router accuracy is computed against real archetype labels."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from kinrt_edge.cli import app


def test_eval_report_on_two_bundles(tiny_bundle, tmp_path):
    demos, labels, report = tmp_path / "demos", tmp_path / "labels.npz", tmp_path / "eval.json"
    runner = CliRunner()
    result = runner.invoke(
        app, ["collect", "--task", "press_button", "--episodes", "2", "-o", str(demos), "--image-size", "32", "--seed", "500"]
    )
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["cluster", str(demos), "--k", "4", "-o", str(labels)])
    assert result.exit_code == 0, result.output
    result = runner.invoke(
        app,
        [
            "eval",
            str(tiny_bundle),
            str(tiny_bundle),
            "--task",
            "press_button,pull_bottle",
            "--episodes",
            "2",
            "--max-steps",
            "30",
            "--data",
            str(demos),
            "--labels",
            str(labels),
            "--json",
            str(report),
            "--out",
            str(tmp_path / "runs"),
            "--crossfade",
            "4",
        ],
    )
    assert result.exit_code == 0, result.output
    data = json.loads(report.read_text())
    assert data["chunk_execution"] == {
        "actions_per_chunk": 25,
        "delay": 2,
        "rtc": None,
        "synchronous": False,
        "crossfade": 4,
        "adaptive_delay": None,
    }
    entry = data["bundles"][str(tiny_bundle)]
    assert set(entry["tasks"]) == {"press_button", "pull_bottle"}
    for row in entry["tasks"].values():
        assert row["episodes"] == 2 and 0 <= row["successes"] <= 2
        assert sum(row["experts"].values()) >= 2  # at least one chunk per episode, each with its expert
    rates = [r["successes"] / r["episodes"] for r in entry["tasks"].values()]
    assert abs(entry["average_success"] - sum(rates) / len(rates)) < 1e-9
    router = entry["router"]
    assert router["frames"] > 10 and 0.0 <= router["accuracy"] <= 1.0
    assert set(router["per_task"]) == {"press_button"}


def test_eval_runs_the_torch_policy_on_the_same_episodes(tiny_checkpoint, tiny_bundle, tmp_path):
    """`--torch`: the checkpoint's torch policy in the same loop; with the same seeds it chooses the experts the bundle does."""
    runner, reports = CliRunner(), {}
    for name, extra in (("bundle", []), ("torch", ["--torch", str(tiny_checkpoint)])):
        path = tmp_path / f"{name}.json"
        result = runner.invoke(
            app,
            [
                "eval",
                str(tiny_bundle),
                *extra,
                "--task",
                "pick_box",
                "--episodes",
                "1",
                "--max-steps",
                "30",
                "--json",
                str(path),
                "--out",
                str(tmp_path / name),
                "--threads",
                "1",
            ],
        )
        assert result.exit_code == 0, result.output
        reports[name] = json.loads(path.read_text())["bundles"]
    (torch_entry,) = reports["torch"].values()
    assert list(reports["torch"]) == [f"torch:{tiny_checkpoint.name}"]
    assert torch_entry["tasks"]["pick_box"]["experts"] == reports["bundle"][str(tiny_bundle)]["tasks"]["pick_box"]["experts"]


def test_router_accuracy_prompts_as_the_bundle_was_trained(held_out_demos, tmp_path):
    """The shipped bundle was trained with other words for the tasks than a set recorded today carries (and with
    fewer prompt tokens than those take): its router is asked with its own prompts, as `run --sim` asks it."""
    from kinrt_edge.runtime.bundle import default_bundle_dir, load_bundle
    from kinrt_edge.sim.evaluate import router_accuracy

    shipped = load_bundle(default_bundle_dir())
    recorded = json.loads((held_out_demos / "dataset.json").read_text())["episodes"][0]["prompt"]
    assert recorded != shipped.task_prompts["press_button"]
    labels = tmp_path / "labels.npz"
    result = CliRunner().invoke(app, ["cluster", str(held_out_demos), "--k", "4", "-o", str(labels)])
    assert result.exit_code == 0, result.output
    router = router_accuracy(default_bundle_dir(), held_out_demos, labels, max_frames=40)
    assert router["frames"] == 40 and set(router["per_task"]) == {"press_button"} and 0.0 <= router["accuracy"] <= 1.0
