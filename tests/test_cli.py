"""The `kinrt-edge` command line itself: version, choice validation, help on every parameter, defaults, one-line errors."""

from __future__ import annotations

import json
import re
from importlib.metadata import version

import pytest
import typer
from typer.testing import CliRunner

import kinrt_edge
from kinrt_edge.cli import app
from kinrt_edge.runtime.bundle import default_bundle_dir

runner = CliRunner()


def flat(output: str) -> str:
    """The output with rich's panel borders and line breaks gone, so a wrapped message still reads as one."""
    return " ".join(re.sub(r"[│╭╮╰╯─]", " ", output).split())


def test_version_is_the_package_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0, result.output
    assert result.output == f"kinrt-edge {kinrt_edge.__version__}\n"
    assert kinrt_edge.__version__ == version("kinrt-edge")  # __init__.py and pyproject.toml agree


@pytest.mark.parametrize(
    "args, option, choices",
    [
        (["init-checkpoint", "--preset", "huge", "-o", "{tmp}/ckpt.pt"], "--preset", ["tiny", "demo", "paper"]),
        (["train", "{tmp}", "--routing", "foo", "-o", "{tmp}/ckpt.pt"], "--routing", ["kinrt", "implicit", "dense"]),
        (["export", "{tmp}/ckpt.pt", "-o", "{tmp}/bundle", "--quantize", "int2"], "--quantize", ["int8", "int8-weights", "int4"]),
        (
            ["run", "--robot", "virtual", "--can-interface", "bogus", "--prompt", "x", "--out", "{tmp}"],
            "--can-interface",
            ["socketcan", "virtual"],
        ),
        (
            ["cluster", "{tmp}", "--source", "bogus", "-o", "{tmp}/labels.npz"],
            "--source",
            ["action+velocity", "action", "velocity", "task"],
        ),
    ],
    ids=["preset", "routing", "quantize", "can-interface", "source"],
)
def test_choice_options_refuse_other_values_naming_the_choices(args, option, choices, tmp_path):
    result = runner.invoke(app, [a.format(tmp=tmp_path) for a in args])
    text = flat(result.output)
    assert result.exit_code == 2, result.output  # a usage error, before any work starts
    assert option in text and all(f"'{c}'" in text for c in choices), result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # refused before anything was written


def _commands():
    group = typer.main.get_command(app)
    return [("kinrt-edge", group), *sorted(group.commands.items())]


def test_the_training_commands_are_registered():
    assert {"init-checkpoint", "cluster", "train", "export", "collect", "check", "eval", "run", "bench"} <= {n for n, _ in _commands()}


@pytest.mark.parametrize("name, command", _commands(), ids=[n for n, _ in _commands()])
def test_every_command_option_and_argument_has_help(name, command):
    assert (command.help or "").strip(), f"{name} has no help text"
    missing = [
        param.opts[0] if param.opts else param.name
        for param in command.params
        if param.name != "help" and not (getattr(param, "help", None) or "").strip()
    ]
    assert not missing, f"{name}: no help text for {missing}"


def test_eval_without_a_bundle_uses_the_embedded_one(tmp_path):
    report_path = tmp_path / "r.json"
    result = runner.invoke(
        app,
        [
            "eval",
            "--task",
            "press_button",
            "--episodes",
            "1",
            "--max-steps",
            "5",
            "--threads",
            "1",
            "--out",
            str(tmp_path / "runs"),
            "--json",
            str(report_path),
        ],
    )
    assert result.exit_code == 0, result.output
    report = json.loads(report_path.read_text())
    assert list(report["bundles"]) == [str(default_bundle_dir())]
    assert report["bundles"][str(default_bundle_dir())]["tasks"]["press_button"]["episodes"] == 1
    assert report["chunk_execution"]["crossfade"] == 10  # switches blended over 10 ticks unless --crossfade says otherwise


def test_run_needs_sim_or_robot_and_says_so_in_one_line(tmp_path):
    result = runner.invoke(app, ["run", "--out", str(tmp_path)])
    assert result.exit_code == 1, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "--sim" in lines[0] and "--robot" in lines[0], result.output
    assert "Traceback" not in result.output
