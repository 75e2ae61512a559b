"""Where `eval` and the sim studies play their episodes (kinrt_edge/sim/episode_pool.py): this process, a spawned process
pool, or a local Ray with 2 workers give the same outcome for every (task, seed); Ray is optional and its absence, or a
cluster that is not there, is one clear line."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from kinrt_edge.cli import app
from studies import paired_gate

# press_button seed 10000 succeeds within 60 steps with the shipped bundle, the other three fail: a mix that a
# worker playing the wrong episode, or a summary filed under the wrong seed, would change
EVAL = ["eval", "--task", "press_button,pull_bottle", "--episodes", "2", "--max-steps", "60"]
EPISODES = [("press_button", 10000), ("press_button", 10001), ("pull_bottle", 10000), ("pull_bottle", 10001)]


def outcomes(folder) -> dict:
    """(task, seed) -> what the episode did, from the episode summaries eval wrote."""
    played = {}
    for path in folder.glob("*_seed*.json"):
        s = json.loads(path.read_text())
        played[s["task"], s["seed"]] = (s["success"], s["steps"], s["chunks"], s["interventions"])
    return played


def closed_port() -> int:
    """A loopback port nothing listens on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ray_and_the_process_pool_play_the_episodes_this_process_plays(tmp_path):
    pytest.importorskip("ray", reason="the ray extra: pip install 'kinrt-edge[ray]'")
    runner, played, reports = CliRunner(), {}, {}
    for name, flags in (("here", ["--jobs", "1", "--threads", "1"]), ("pool", ["--jobs", "2"]), ("ray", ["--ray", "--jobs", "2"])):
        out, report = tmp_path / name, tmp_path / f"{name}.json"
        result = runner.invoke(app, [*EVAL, *flags, "--out", str(out), "--json", str(report)])
        assert result.exit_code == 0, result.output
        played[name] = outcomes(out / "default_bundle")
        reports[name] = json.loads(report.read_text())["bundles"]
        summary = json.loads((out / "default_bundle" / "summary.json").read_text())["episodes"]
        assert [(s["task"], s["seed"]) for s in summary] == EPISODES  # in (task, seed) order, however they finished
    assert sorted(played["here"]) == EPISODES
    assert sorted(success for success, *_ in played["here"].values()) == [False, False, False, True]
    assert played["pool"] == played["here"]
    assert played["ray"] == played["here"]
    assert reports["pool"] == reports["here"] and reports["ray"] == reports["here"]


def test_a_ray_cluster_that_is_not_there_is_one_line_not_a_traceback(tmp_path):
    pytest.importorskip("ray", reason="the ray extra: pip install 'kinrt-edge[ray]'")
    address = f"127.0.0.1:{closed_port()}"
    result = CliRunner().invoke(app, [*EVAL, "--ray-address", address, "--out", str(tmp_path / "runs")])
    assert result.exit_code == 1, result.output
    assert f"--ray-address {address}: no Ray cluster answers there" in result.output
    assert "Traceback" not in result.output and not (tmp_path / "runs").exists()  # refused before any episode


def test_a_study_refuses_an_absent_cluster_as_a_usage_error(tmp_path, capsys):
    address = f"127.0.0.1:{closed_port()}"
    with pytest.raises(SystemExit) as stop:
        paired_gate.main(["a", "b", "--ray-address", address, "--out", str(tmp_path)])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "no Ray cluster answers there" in err or "pip install 'kinrt-edge[ray]'" in err


def test_without_ray_installed_the_flag_says_how_to_install_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError, as where the extra is not installed
    result = CliRunner().invoke(app, [*EVAL, "--ray", "--out", str(tmp_path / "runs")])
    assert result.exit_code == 1, result.output
    assert "pip install 'kinrt-edge[ray]'" in result.output and "Traceback" not in result.output


def test_ray_is_imported_only_when_asked_for():
    code = (
        "import sys, kinrt_edge.cli, kinrt_edge.sim.evaluate, kinrt_edge.sim.episode_pool, studies.delay_study, studies.paired_gate; "
        "print('ray' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
