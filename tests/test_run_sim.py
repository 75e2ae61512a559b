"""`kinrt-edge run --sim` end to end, headless: a real exported bundle, ONNX Runtime, MuJoCo, safety, video.

The tiny bundle is untrained, so these tests check the loop's machinery
(summary JSON, interventions, latency figures, video), not task success.
"""

import json

import cv2
import pytest
from typer.testing import CliRunner

from kinrt_edge.cli import app
from kinrt_edge.core.joints import JOINT_NAMES
from kinrt_edge.core.tasks import PROMPTS
from kinrt_edge.data.video import video_info
from kinrt_edge.runtime.chunk_execution import ChunkExecution
from kinrt_edge.safety import Reason
from kinrt_edge.sim.tasks import TASK_NAMES

runner = CliRunner()


def run_cli(*args):
    return runner.invoke(app, ["run", *map(str, args)])


def test_a_short_episode_writes_its_summary_and_video(tiny_bundle, tmp_path):
    video = tmp_path / "run.mp4"
    result = run_cli(
        "--sim",
        "--bundle",
        tiny_bundle,
        "--task",
        "press_button",
        "--episodes",
        "2",
        "--seed",
        "3",
        "--max-steps",
        "30",
        "--actions-per-chunk",
        "10",
        "--crossfade",
        "3",
        "--threads",
        "1",
        "--record",
        video,
        "--out",
        tmp_path / "runs",
        "--fast",
    )
    assert result.exit_code == 0, result.output
    summaries = []
    for seed in (3, 4):
        summary = json.loads((tmp_path / "runs" / f"press_button_seed{seed}.json").read_text())
        summaries.append(summary)
        assert summary["task"] == "press_button" and summary["seed"] == seed
        assert summary["chunk_execution"] == ChunkExecution(actions_per_chunk=10, crossfade=3).to_dict()  # the flags, whole
        assert isinstance(summary["success"], bool)
        assert summary["steps"] == 30 or summary["success"]
        assert summary["chunks"] == 1 + (summary["steps"] - 1) // 10
        assert set(summary["interventions"]) <= {r.value for r in Reason}  # every reason a known one
        for stage in ("infer", "prefix", "denoise", "safety", "observe"):
            assert set(summary["latency_ms"][stage]) == {"p50", "p95"}
            assert summary["latency_ms"][stage]["p95"] >= summary["latency_ms"][stage]["p50"] > 0
        jump = summary["boundary_jump"]
        assert jump["sent_joint"] in JOINT_NAMES and 0 < jump["sent_max"] <= 0.2 + 1e-9  # v_max * dt at most
        assert jump["policy_joint"] in JOINT_NAMES and jump["policy_max"] > 0  # the policy's own, before the crossfade
        assert summary["control_period"]["paced"] is False
        assert summary["sim_warnings"] == {}
    run_summary = json.loads((tmp_path / "runs" / "summary.json").read_text())
    assert [e["seed"] for e in run_summary["episodes"]] == [3, 4]

    info = video_info(video)
    assert (info.codec, info.pix_fmt) == ("h264", "yuv420p")  # what browsers play
    assert info.frames == sum(s["steps"] for s in summaries) and info.fps == 20
    assert (info.height, info.width) == (240 + 22, 3 * 240)  # three camera views side by side under a caption
    capture = cv2.VideoCapture(str(video))  # and another decoder reads it too
    ok, frame = capture.read()
    capture.release()
    assert ok and frame.shape == (240 + 22, 3 * 240, 3) and frame.std() > 5  # a picture, not a blank
    assert not list(tmp_path.glob(".*partial*"))  # written under a temporary name, then moved


def test_realtime_episode_reports_control_jitter(tiny_bundle, tmp_path):
    result = run_cli(
        "--sim",
        "--bundle",
        tiny_bundle,
        "--task",
        "pick_box",
        "--max-steps",
        "12",
        "--actions-per-chunk",
        "5",
        "--threads",
        "1",
        "--out",
        tmp_path,
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "pick_box_seed0.json").read_text())
    assert summary["prompt"] == PROMPTS["pick_box"]  # the tiny bundle lists no task_prompts: the DIYRobot's prompt is sent
    period = summary["control_period"]
    assert period["paced"] is True and period["nominal_ms"] == 50.0
    assert set(period["jitter_ms"]) == {"p50", "p99"} and period["max_jitter_ms"] >= period["jitter_ms"]["p50"]


def test_a_rate_the_bundle_was_not_trained_for_is_refused(tiny_bundle, tmp_path):
    result = run_cli("--sim", "--bundle", tiny_bundle, "--task", "pick_box", "--control-hz", "10", "--out", tmp_path)
    assert result.exit_code == 1
    assert "trained for 20 Hz" in result.output and "--control-hz 20" in result.output


@pytest.mark.parametrize(
    "args,message,code",
    [
        (["--task", "fold_laundry"], "unknown task", 2),  # a usage error, before anything loads
        (["--actions-per-chunk", "60"], "horizon", 1),
        (["--crossfade", "-1"], "--crossfade", 2),
        (["--actions-per-chunk", "10", "--delay", "10"], "a delay of 10 ticks needs more actions per chunk", 1),
    ],
)
def test_bad_options_get_one_clear_error(tiny_bundle, tmp_path, args, message, code):
    result = run_cli("--sim", "--bundle", tiny_bundle, "--out", tmp_path, *args)
    assert result.exit_code == code and message in " ".join(result.output.split()), result.output


def test_an_explicit_prompt_wins_and_a_prompt_too_long_is_refused_before_the_run(tiny_bundle, tmp_path):
    args = ["--sim", "--bundle", tiny_bundle, "--task", "press_button,pull_bottle", "--max-steps", "2", "--fast", "--threads", "1"]
    result = run_cli(*args, "--prompt", "press it", "--out", tmp_path / "ok")
    assert result.exit_code == 0, result.output
    for task in ("press_button", "pull_bottle"):
        assert json.loads((tmp_path / "ok" / f"{task}_seed0.json").read_text())["prompt"] == "press it"
    result = run_cli(*args, "--prompt", "press " * 60, "--out", tmp_path / "long")
    assert result.exit_code == 1 and "tokens" in result.output and "at most 64" in " ".join(result.output.split()), result.output
    assert not (tmp_path / "long" / "press_button_seed0.json").exists()


def test_a_folder_that_is_not_a_bundle_is_refused(tmp_path):
    result = run_cli("--sim", "--bundle", tmp_path, "--out", tmp_path)
    assert result.exit_code == 1 and "not a bundle" in result.output


def test_run_needs_a_target():
    result = run_cli("--task", "pick_box")
    assert result.exit_code == 1 and "--sim" in result.output


def test_every_task_is_offered():
    help_text = runner.invoke(app, ["run", "--help"], env={"COLUMNS": "200"}).output
    for name in TASK_NAMES:
        assert name in help_text
