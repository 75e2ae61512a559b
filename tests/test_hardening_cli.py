"""Hardening of the `kinrt-edge` command line: bounded thread counts, outputs refused before any episode,
seeds >= 0, user text printed literally (no rich markup) and shortened, non-finite bundle outputs refused.

Real ONNX Runtime and MuJoCo throughout; episodes are a few steps long."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
from typer.testing import CliRunner

from kinrt_edge.cli import app
from kinrt_edge.core.manifest import read_manifest, write_manifest

runner = CliRunner()
CORES = os.cpu_count() or 1
SHORT_RUN = ["--task", "press_button", "--max-steps", "3", "--fast"]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def squeezed(output: str) -> str:
    """The output without any whitespace or panel borders, so wrapped paths and messages still match."""
    return "".join(ch for ch in output if not ch.isspace() and ch not in "│╭╮╰╯─")


def tail(path: Path) -> str:
    """What a message surely shows of a path: long ones are shortened in the middle, their last 40 characters kept
    (kinrt_edge/core/text.py)."""
    return str(path)[-36:]


def assert_one_clear_error(result, *needles, code=1):
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output and not isinstance(result.exception, (ValueError, OSError)), result.output
    if code == 1:  # clear_errors: one line
        assert len(result.output.strip().splitlines()) == 1, result.output
    for needle in needles:
        assert squeezed(needle) in squeezed(result.output), result.output


@pytest.fixture
def a_file(tmp_path) -> Path:
    """A regular file: a path under it can be neither created nor written, even by root."""
    path = tmp_path / "file.txt"
    path.write_text("x")
    return path


# --------------------------------------------------------------------------- threads


def _thread_cmd(name, bundle, tmp_path, threads):
    return {
        "check": ["check", bundle, "--threads", threads],
        "run": ["run", "--sim", "--bundle", bundle, *SHORT_RUN, "--threads", threads, "--out", tmp_path / "runs"],
        "eval": ["eval", bundle, "--task", "press_button", "--episodes", "1", "--max-steps", "3", "--threads", threads, "--out", tmp_path / "runs"],
        "bench": [
            "bench", bundle, "--backends", "ort", "--iters", "1", "--warmup", "0", "--fidelity-samples", "1", "--no-probes", "--threads", threads,
        ],
    }[name]  # fmt: skip


@pytest.mark.parametrize("command", ["check", "run", "eval", "bench"])
def test_more_threads_than_cores_are_refused_naming_the_core_count(command, tiny_bundle, tmp_path):
    result = invoke(*_thread_cmd(command, tiny_bundle, tmp_path, CORES + 1))
    assert_one_clear_error(result, "'--threads'", f"{CORES + 1} threads", f"{CORES} core", code=2)
    assert not (tmp_path / "runs").exists()  # refused before any work


def test_as_many_threads_as_cores_are_accepted(tiny_bundle):
    result = invoke("check", tiny_bundle, "--threads", CORES)
    assert result.exit_code == 0, result.output


# --------------------------------------------------------------------------- outputs


def test_an_unwritable_out_folder_is_refused_before_the_episode(tiny_bundle, a_file):
    out = a_file / "runs"
    result = invoke("run", "--sim", "--bundle", tiny_bundle, *SHORT_RUN, "--out", out)
    assert_one_clear_error(result, tail(out), "--out")
    assert "seed 0:" not in result.output  # no episode ran


def test_a_record_under_a_file_is_refused_before_the_episode(tiny_bundle, a_file, tmp_path):
    video = a_file / "run.mp4"
    result = invoke("run", "--sim", "--bundle", tiny_bundle, *SHORT_RUN, "--record", video, "--out", tmp_path / "runs")
    assert_one_clear_error(result, tail(video), "--record")
    assert not (tmp_path / "runs").exists()


def test_a_record_onto_a_folder_is_refused_before_the_episode(tiny_bundle, tmp_path):
    video = tmp_path / "video.mp4"
    video.mkdir()  # os.replace onto it would fail only after the whole run
    result = invoke("run", "--sim", "--bundle", tiny_bundle, *SHORT_RUN, "--record", video, "--out", tmp_path / "runs")
    assert_one_clear_error(result, tail(video), "folder")
    assert not (tmp_path / "runs").exists()


def test_a_record_that_is_not_mp4_is_refused_before_loading(tmp_path):
    result = invoke(
        "run", "--sim", "--bundle", tmp_path / "no-bundle", *SHORT_RUN, "--record", tmp_path / "run.avi", "--out", tmp_path / "r"
    )
    assert_one_clear_error(result, "run.avi", ".mp4")


def test_eval_refuses_unwritable_json_and_out_before_the_episodes(tiny_bundle, a_file, tmp_path):
    base = ["eval", tiny_bundle, "--task", "press_button", "--episodes", "1", "--max-steps", "3"]
    result = invoke(*base, "--out", tmp_path / "runs", "--json", a_file / "report.json")
    assert_one_clear_error(result, tail(a_file / "report.json"), "--json")
    assert not (tmp_path / "runs").exists()
    result = invoke(*base, "--out", a_file / "runs")
    assert_one_clear_error(result, tail(a_file / "runs"), "--out")
    assert "evaluating" not in result.output


def test_bench_refuses_an_unwritable_json_before_benchmarking(tiny_bundle, a_file):
    target = a_file / "bench.json"
    result = invoke(
        "bench", tiny_bundle, "--backends", "ort", "--iters", "1", "--warmup", "0", "--no-probes", "--threads", "1", "--json", target
    )
    assert_one_clear_error(result, tail(target), "--json")


def test_the_robot_run_refuses_an_unwritable_out_before_connecting(a_file):
    out = a_file / "runs"
    result = invoke("run", "--robot", "virtual", "--task", "pick_box", "--max-steps", "3", "--out", out)
    assert_one_clear_error(result, tail(out), "--out")


def test_collect_refuses_an_unwritable_output_before_recording(a_file):
    out = a_file / "data"
    result = invoke("collect", "--task", "press_button", "--episodes", "1", "--image-size", "16", "-o", out)
    assert_one_clear_error(result, tail(out), "--output")


def test_a_refused_output_leaves_no_folder_behind(tmp_path):
    out = tmp_path / "new" / "runs"
    result = invoke("run", "--sim", "--bundle", tmp_path / "no-bundle", *SHORT_RUN, "--out", out)
    assert result.exit_code == 1 and "not a bundle" in result.output, result.output
    assert not (tmp_path / "new").exists()  # the writability probe cleans up what it made


# --------------------------------------------------------------------------- seeds and rates


@pytest.mark.parametrize(
    "args",
    [
        ["run", "--sim", *SHORT_RUN],
        ["eval", "--task", "press_button", "--episodes", "1", "--max-steps", "3"],
        ["collect", "--task", "press_button", "--episodes", "1"],
    ],
    ids=["run", "eval", "collect"],
)
def test_negative_seeds_are_refused(args, tmp_path):
    out = ["-o", tmp_path / "data"] if args[0] == "collect" else ["--out", tmp_path / "runs"]
    result = invoke(*args, *out, "--seed", "-5")
    assert_one_clear_error(result, "'--seed'", "greater than or equal to 0", code=2)
    assert list(tmp_path.iterdir()) == []


def test_a_zero_control_rate_is_refused(tmp_path):
    result = invoke("run", "--sim", *SHORT_RUN, "--control-hz", "0", "--out", tmp_path)
    assert_one_clear_error(result, "--control-hz", code=2)


# --------------------------------------------------------------------------- user text through rich


def test_a_bundle_path_with_markup_is_printed_literally_by_check(tiny_bundle, tmp_path):
    bundle = tmp_path / "[/x]" / "[bold]b"
    shutil.copytree(tiny_bundle, bundle)
    result = invoke("check", bundle, "--threads", "1")
    assert result.exit_code == 0, result.output
    assert "[/x]/[bold]b" in squeezed(result.output)


def test_eval_prints_bundle_paths_with_markup_literally(tiny_bundle, tmp_path):
    bundle = tmp_path / "[/x]" / "[red]b"
    shutil.copytree(tiny_bundle, bundle)
    args = ["eval", bundle, "--task", "press_button", "--episodes", "1", "--max-steps", "3", "--threads", "1"]
    result = invoke(*args, "--out", tmp_path / "runs", "--json", tmp_path / "[/j].json")
    assert result.exit_code == 0, result.output
    text = squeezed(result.output)
    assert "evaluating" in text and "[/x]/[red]b" in text and "[red]b" in text.split("evaluating", 1)[1] and "[/j].json" in text


def test_a_video_path_with_markup_is_printed_literally(tiny_bundle, tmp_path):
    video = tmp_path / "[/x]" / "run.mp4"
    result = invoke("run", "--sim", "--bundle", tiny_bundle, *SHORT_RUN, "--threads", "1", "--record", video, "--out", tmp_path / "runs")
    assert result.exit_code == 0, result.output
    assert video.is_file() and f"video:{video}" in squeezed(result.output)


def test_an_error_about_a_path_with_markup_keeps_the_brackets(tmp_path):
    result = invoke("run", "--sim", "--bundle", tmp_path / "[/x]" / "[models.NAME]", *SHORT_RUN, "--out", tmp_path / "r")
    assert_one_clear_error(result, "[/x]/[models.NAME]", "not a bundle")


@pytest.mark.parametrize("task", ["[/x]", "[red]nope"])
def test_a_task_name_with_markup_is_echoed_literally(task, tmp_path):
    result = invoke("run", "--sim", "--task", task, "--out", tmp_path)
    assert_one_clear_error(result, f"'{task}'", "unknown task", code=2)


def test_long_inputs_are_shortened_in_errors(tmp_path):
    result = invoke("run", "--sim", "--task", "x" * 5000, "--out", tmp_path)
    assert_one_clear_error(result, "unknown task", "…", code=2)
    assert len(result.output) < 600, result.output
    result = invoke("run", "--sim", *SHORT_RUN, "--record", tmp_path / ("v" * 3000 + ".avi"), "--out", tmp_path / "r")
    assert_one_clear_error(result, ".mp4", "…")
    assert len(result.output) < 300, result.output


# --------------------------------------------------------------------------- non-finite outputs


def _poison(bundle: Path, graph: str, data_file: str) -> None:
    """Overwrite one weight (stored in `data_file`) of `graph` with NaN, in place, and re-hash the bundle."""
    model = onnx.load(bundle / graph, load_external_data=False)
    for tensor in model.graph.initializer:
        info = {e.key: e.value for e in tensor.external_data}
        if tensor.data_type == onnx.TensorProto.FLOAT and info.get("location") == data_file and int(info.get("length", 0)) >= 4096:
            with open(bundle / data_file, "r+b") as f:
                f.seek(int(info.get("offset", 0)))
                f.write(np.full(int(info["length"]) // 4, np.nan, np.float32).tobytes())
            write_manifest(bundle, read_manifest(bundle))
            return
    raise AssertionError(f"no float weight of {graph} in {data_file}")


@pytest.mark.parametrize(
    "graph, data_file, router_finite",
    [("prefix.onnx", "prefix.data", False), ("expert_0.onnx", "experts_shared.data", True)],  # shared: whichever expert is routed to
    ids=["prefix", "experts"],
)
def test_check_fails_on_non_finite_outputs(graph, data_file, router_finite, tiny_bundle, tmp_path):
    bundle = tmp_path / "nan"
    shutil.copytree(tiny_bundle, bundle)
    _poison(bundle, graph, data_file)
    result = invoke("check", bundle, "--threads", "1")
    assert_one_clear_error(result, "not finite", "actions", "re-export")
    assert ("router probs" in result.output) is not router_finite, result.output
