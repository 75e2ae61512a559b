"""How chunks are executed is one frozen object: one default and one range per option, a flag for each, passed whole
to the executor and nested whole in the sim, robot and eval options. These tests hold that contract, so adding an
option touches the object, its flag and its tests only."""

from __future__ import annotations

import dataclasses
import inspect
import json

import pytest
from typer.testing import CliRunner

from kinrt_edge import cli_support
from kinrt_edge.cli import app
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.robot.run import RobotRunOptions
from kinrt_edge.runtime.chunk_execution import ChunkExecution
from kinrt_edge.sim.run import SimRunOptions
from studies import delay_study, paired_gate

FIELDS = [f.name for f in dataclasses.fields(ChunkExecution)]
runner = CliRunner()


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def test_it_is_frozen_and_round_trips_through_the_episode_json():
    chunks = ChunkExecution(actions_per_chunk=10, delay=3, rtc=True, synchronous=False, crossfade=4, adaptive_delay=False)
    with pytest.raises(dataclasses.FrozenInstanceError):
        chunks.delay = 5
    assert set(chunks.to_dict()) == set(FIELDS)
    assert ChunkExecution.from_dict(json.loads(json.dumps(chunks.to_dict()))) == chunks
    assert ChunkExecution.from_dict({"delay": 4}) == ChunkExecution(delay=4)  # a missing field takes its default


@pytest.mark.parametrize(
    "change,message",
    [
        ({"actions_per_chunk": 0}, "actions_per_chunk must be a whole number >= 1, got 0"),
        ({"delay": -1}, "delay must be a whole number >= 0, got -1"),
        ({"delay": 2.5}, "delay must be a whole number >= 0, got 2.5"),
        ({"crossfade": True}, "crossfade must be a whole number >= 0, got True"),
        ({"synchronous": None}, "synchronous must be true or false, got None"),
        ({"rtc": "yes"}, "rtc must be true, false or null (automatic), got 'yes'"),
        ({"adaptive_delay": 1}, "adaptive_delay must be true, false or null (automatic), got 1"),
        ({"actions_per_chunk": 5, "delay": 5}, "a delay of 5 ticks needs more actions per chunk than that"),
    ],
)
def test_out_of_range_options_are_one_clear_error(change, message):
    with pytest.raises(ConfigError) as err:
        ChunkExecution(**change)
    assert message in str(err.value)


def test_a_recorded_file_that_does_not_fit_names_the_file_and_the_field():
    with pytest.raises(ConfigError, match=r"ep\.json: unknown chunk-execution options \['lead_steps'\]"):
        ChunkExecution.from_dict({"lead_steps": 2}, source="ep.json")
    with pytest.raises(ConfigError, match=r"ep\.json: chunk execution: crossfade must be a whole number >= 0, got -2"):
        ChunkExecution.from_dict({"crossfade": -2}, source="ep.json")
    with pytest.raises(ConfigError, match="ep.json: expected an object"):
        ChunkExecution.from_dict([1, 2], source="ep.json")


@pytest.mark.parametrize("command", ["run", "eval"])
def test_every_field_has_a_flag_with_the_objects_default(command):
    assert set(cli_support.CHUNK_FLAGS) == set(FIELDS)
    for name, (_, option) in cli_support.CHUNK_FLAGS.items():
        assert option().default == getattr(ChunkExecution(), name), name  # one default: the object's
    result = runner.invoke(app, [command, "--help"], env={"COLUMNS": "250"})
    assert result.exit_code == 0, result.output
    for name in FIELDS:
        assert flag(name) in result.output, f"{command} --help lists no {flag(name)}"


def test_a_field_without_a_flag_is_refused_when_the_command_is_made(monkeypatch):
    monkeypatch.delitem(cli_support.CHUNK_FLAGS, "crossfade")
    with pytest.raises(TypeError, match="must name every ChunkExecution field"):
        cli_support.chunk_execution_flags(lambda chunks=None: chunks)


def test_the_flags_make_one_object_and_refuse_a_bad_one_in_one_line(tmp_path):
    seen = []
    command = cli_support.chunk_execution_flags(lambda out, chunks: seen.append((out, chunks)))
    command(out="x", **{name: getattr(ChunkExecution(), name) for name in FIELDS} | {"delay": 4, "rtc": False})
    assert seen == [("x", ChunkExecution(delay=4, rtc=False))]
    result = runner.invoke(app, ["run", "--sim", "--out", str(tmp_path), "--actions-per-chunk", "3", "--delay", "3"])
    assert result.exit_code == 1 and len(result.output.strip().splitlines()) == 1, result.output
    assert "a delay of 3 ticks needs more actions per chunk" in result.output


@pytest.mark.parametrize("options", [SimRunOptions, RobotRunOptions])
def test_the_run_options_nest_the_object_rather_than_copy_its_fields(options):
    names = {f.name: f for f in dataclasses.fields(options)}
    assert names["chunks"].type in (ChunkExecution, "ChunkExecution") and names["chunks"].default == ChunkExecution()
    copied = set(names) & set(FIELDS)
    assert not copied, f"{options.__name__} copies {sorted(copied)} of ChunkExecution"


def test_the_studies_take_the_same_object_and_its_defaults():
    cell = delay_study.Cell("async+inpaint", 3, 10)
    base = ChunkExecution(crossfade=4, adaptive_delay=False)
    assert cell.chunks(base) == ChunkExecution(actions_per_chunk=10, delay=3, rtc=True, crossfade=4, adaptive_delay=False)
    assert delay_study.Cell("synchronous", 3, 10).chunks(base).crossfade == 0  # a stopped robot has nothing to blend from
    assert delay_study._parser().parse_args(["--plain", "b"]).crossfade == ChunkExecution().crossfade
    for fn in (delay_study.cell_jobs, paired_gate.run_gate):
        defaults = [p.default for p in inspect.signature(fn).parameters.values() if isinstance(p.default, ChunkExecution)]
        assert defaults == [ChunkExecution()], fn.__name__
