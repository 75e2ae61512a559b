"""`kinrt-edge run --robot virtual` end to end: a real exported bundle, ONNX Runtime, safety, the bridge, virtual motors.

The tiny bundle is untrained: these tests check the loop's machinery and what
reaches the motors, not task success.
"""

import json

from typer.testing import CliRunner

from kinrt_edge.cli import app
from kinrt_edge.core.joints import CAMERA_NAMES
from kinrt_edge.core.tasks import PROMPTS
from kinrt_edge.runtime.chunk_execution import ChunkExecution

runner = CliRunner()


def run_cli(*args):
    return runner.invoke(app, ["run", *map(str, args)])


def test_a_short_virtual_robot_episode_writes_its_summary(tiny_bundle, tmp_path):
    out = tmp_path / "runs"
    result = run_cli(
        "--robot",
        "virtual",
        "--bundle",
        tiny_bundle,
        "--prompt",
        "press the button",
        "--max-steps",
        "20",
        "--actions-per-chunk",
        "10",
        "--threads",
        "1",
        "--out",
        out,
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "robot_episode0.json").read_text())
    assert summary["robot"] == "virtual" and summary["prompt"] == "press the button"
    assert summary["steps"] == 20 and summary["chunks"] == 2
    assert summary["chunk_execution"] == ChunkExecution(actions_per_chunk=10).to_dict()  # the flags, whole
    assert summary["control_period"]["paced"] is True and summary["control_period"]["jitter_ms"]["p99"] >= 0
    assert summary["latency_ms"]["infer"]["p50"] > 0
    bridge = summary["bridge"]
    assert bridge["interface"] == "virtual" and not bridge["dry_run"] and bridge["trip"] is None
    assert bridge["cycles"] >= 20 and bridge["frames_sent"] >= 20 * 14
    assert set(bridge["camera_frames"]) == set(CAMERA_NAMES) and min(bridge["camera_frames"].values()) > 0
    run_summary = json.loads((out / "summary.json").read_text())
    assert [e["episode"] for e in run_summary["episodes"]] == [0]
    shutdown = run_summary["bridge"]["shutdown"]
    assert shutdown["parked"] and shutdown["done"] and shutdown["reason"] == "end of run"  # parked, then all disabled
    assert "parked and disabled" in result.output


def test_dry_run_enables_no_motor(tiny_bundle, tmp_path):
    out = tmp_path / "runs"
    result = run_cli(
        "--robot",
        "virtual",
        "--dry-run",
        "--bundle",
        tiny_bundle,
        "--task",
        "press_button",
        "--max-steps",
        "5",
        "--actions-per-chunk",
        "5",
        "--threads",
        "1",
        "--out",
        out,
    )
    assert result.exit_code == 0, result.output
    run_summary = json.loads((out / "summary.json").read_text())
    # --task names the prompt: the tiny bundle lists no task_prompts, so the DIYRobot's own
    assert run_summary["prompt"] == PROMPTS["press_button"] and run_summary["bridge"]["dry_run"]
    assert not run_summary["bridge"]["shutdown"]["parked"] and not run_summary["bridge"]["shutdown"]["damped"]


def test_robot_errors_are_one_clear_line(tiny_bundle, tmp_path):
    result = run_cli("--robot", "virtual", "--bundle", tiny_bundle, "--out", tmp_path)
    assert result.exit_code == 1 and "give --prompt" in result.output
    bad = tmp_path / "motors.toml"
    bad.write_text("[[motor]]\njoint = 3\n")
    result = run_cli("--robot", "virtual", "--bundle", tiny_bundle, "--prompt", "x", "--motors", bad, "--out", tmp_path)
    assert result.exit_code == 1 and "motor[0]" in result.output and "Traceback" not in result.output
    synthetic = [arg for name in CAMERA_NAMES for arg in ("--camera", f"{name}=synthetic")]
    result = run_cli(
        "--robot", "can9", "--can-interface", "socketcan", *synthetic, "--bundle", tiny_bundle, "--prompt", "x", "--out", tmp_path
    )  # no SocketCAN here, and no can9 anywhere
    assert result.exit_code == 1 and "cannot open CAN channel 'can9'" in result.output
    result = run_cli("--robot", "can9", "--can-interface", "no-such-interface", "--prompt", "x", "--out", tmp_path)
    assert result.exit_code == 2 and "socketcan" in result.output  # refused before anything opens, naming the choices
    result = run_cli("--robot", "virtual", "--camera", "base_0_rgb", "--bundle", tiny_bundle, "--prompt", "x", "--out", tmp_path)
    assert result.exit_code == 1 and "--camera takes NAME=SOURCE" in result.output
