"""The embedded default bundle: the trained KinRT demo policy that `kinrt-edge run --sim` uses."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from kinrt_edge.cli import app
from kinrt_edge.core import tokenizer
from kinrt_edge.core.tasks import DEMO_PROMPTS, PROMPTS
from kinrt_edge.runtime.bundle import default_bundle_dir, load_bundle
from kinrt_edge.sim.run import SimRunOptions, run_sim

EASY = ("press_button", 10000)  # a held-out seed (training demos used seeds < 1000)


def test_default_bundle_is_a_verified_trained_kinrt_policy():
    manifest = load_bundle(default_bundle_dir())  # every sha256 checked
    assert manifest.num_experts == 4 and manifest.config.top_k == 1
    extra = manifest.checkpoint_extra
    assert extra["train"]["routing"] == "kinrt" and extra["step"] >= 1000
    assert manifest.parity["router_agreement"] == 1.0


def test_default_bundle_solves_an_easy_seed_headless(tmp_path):
    task, seed = EASY
    options = SimRunOptions(tasks=(task,), episodes=1, seed=seed, realtime=False, threads=1, out_dir=tmp_path)
    [summary] = run_sim(None, options)
    assert summary["success"], summary
    assert (tmp_path / f"{task}_seed{seed}.json").is_file()


def test_default_bundle_lists_and_gets_the_demo_prompts_it_was_trained_with(tmp_path):
    manifest = load_bundle(default_bundle_dir())  # the contract digest sealed in prefix.onnx still matches
    assert manifest.task_prompts == DEMO_PROMPTS
    # it keeps its own 71-word vocabulary: the grown BASE_WORDS only reach models trained from now on
    assert manifest.config.vocab_size == manifest.tokenizer.vocab_size == tokenizer.WORD_OFFSET + 71 < tokenizer.DEFAULT.vocab_size
    result = CliRunner().invoke(
        app, ["run", "--sim", "--task", "pick_box", "--max-steps", "3", "--fast", "--threads", "1", "--out", str(tmp_path)]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "pick_box_seed0.json").read_text())
    assert summary["prompt"] == DEMO_PROMPTS["pick_box"] == "pick up the box and place it on the book"
    assert DEMO_PROMPTS["pick_box"] in " ".join(result.output.split())  # printed too


def test_a_robot_run_by_task_name_gets_the_bundles_prompt_else_the_diyrobots(tiny_bundle):
    from kinrt_edge.robot.run import resolve_prompt

    assert resolve_prompt(None, "pick_box") == DEMO_PROMPTS["pick_box"]  # the embedded bundle lists its demo prompts
    assert resolve_prompt(None, "pick_box", tiny_bundle) == PROMPTS["pick_box"]  # a bundle listing none
    assert resolve_prompt("put it down", "pick_box") == "put it down"  # --prompt always wins
