"""What every `kinrt-edge` command shares, the edge's and the ones the training side registers:
the stderr console, one-line errors, choice options that list and check their values, bounded thread
counts, and outputs checked for writability before any work starts."""

from __future__ import annotations

import functools
import inspect
import os
import tempfile
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import Any, Literal, Optional

import can
import typer
from rich.console import Console
from rich.markup import escape

from firmware_bridge.errors import BridgeError
from kinrt_edge.core.config import PRESETS, ROUTINGS
from kinrt_edge.core.errors import ConfigError, KinRTError
from kinrt_edge.core.manifest import QUANTIZATIONS
from kinrt_edge.core.paligemma_tokenizer import FORMATS as PROMPT_FORMATS
from kinrt_edge.core.tasks import resolve_tasks
from kinrt_edge.core.text import shorten
from kinrt_edge.core.transforms import StateMode
from kinrt_edge.data.archetypes import SOURCES
from kinrt_edge.runtime.chunk_execution import MINIMUM, ChunkExecution

console = Console(stderr=True, soft_wrap=True)  # one error = one line, never wrapped
DEFAULT_CHUNKS = ChunkExecution()  # the flags' defaults are the options object's own


def clear_errors(fn):
    """Print a KinRTError (or the CAN bridge's BridgeError) as one line and exit 1 instead of a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (KinRTError, BridgeError) as err:
            console.print(f"[bold red]error:[/] {escape(str(err))}")  # messages hold [brackets], e.g. kinrt-edge[export]
            raise typer.Exit(1) from None

    return wrapper


def task_list(spec: str) -> str:
    """Callback of the --task options: 'all' or comma-separated task names, refused naming the valid ones."""
    try:
        resolve_tasks(spec)
    except ConfigError as err:
        raise typer.BadParameter(str(err)) from None
    return spec


def cores() -> int:
    return os.cpu_count() or 1


def thread_count(value: int | None) -> int | None:
    """Callback of the --threads options: ONNX Runtime starts however many intra-op threads it is told
    (100000 of them: a hang while memory grows), so more than the machine's cores is refused."""
    if value is not None and value > cores():
        n = cores()
        raise typer.BadParameter(f"{value} threads, but this machine has {n} core{'s' * (n != 1)} (os.cpu_count()); give 1 to {n}")
    return value


def _unwritable(folder: Path) -> str | None:
    """Why ``folder`` cannot be created and written to, or None. Probes by doing it (root ignores
    permission bits), then removes the probe and any folder it made: a refused run leaves nothing."""
    folder = Path(folder)
    blocker = next((p for p in (folder, *folder.parents) if p.is_file()), None)
    if blocker is not None:
        return f"{shorten(blocker)} is a file, not a folder"
    made = [p for p in (folder, *folder.parents) if not p.exists()]  # deepest first
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".kinrt-probe-"):
            pass
    except OSError as err:
        return err.strerror or type(err).__name__
    finally:
        for p in made:
            try:
                p.rmdir()
            except OSError:
                pass
    return None


def check_output_folder(path: Path, option: str) -> None:
    """Refuse an output folder that cannot be written before the episodes start, not after them."""
    reason = _unwritable(path)
    if reason:
        raise ConfigError(f"{option} {shorten(path)}: cannot create or write this folder ({reason}); choose a folder you can write to")


def check_output_file(path: Path, option: str, suffix: str | None = None) -> None:
    """Refuse an output file (its suffix, a folder in its place, its folder) before the work that fills it."""
    path = Path(path)
    if suffix and path.suffix.lower() != suffix:
        raise ConfigError(f"{option} {shorten(path)}: this writes a {suffix} file; give a name ending in {suffix}")
    if path.is_dir():
        raise ConfigError(f"{option} {shorten(path)}: this is a folder; give a file name (e.g. {shorten(path / ('out' + (suffix or '')))})")
    reason = _unwritable(path.parent)
    if reason:
        raise ConfigError(f"{option} {shorten(path)}: cannot create or write its folder ({reason}); choose a path you can write to")


# Choice options: typer lists a Literal's values in --help and refuses anything else, naming them.
PresetName = Literal[tuple(PRESETS)]
RoutingName = Literal[ROUTINGS]
QuantizationName = Literal[QUANTIZATIONS]
ClusterSource = Literal[SOURCES]
StateModeName = Literal[tuple(m.value for m in StateMode)]
PromptFormatName = Literal[PROMPT_FORMATS]  # openpi's prompt layouts (SentencePiece tokenizer)
RouterType = Literal["linear", "mlp"]
ActionModeName = Literal["delta", "absolute"]
CanInterface = Literal[tuple(sorted(can.interfaces.VALID_INTERFACES))]  # python-can's, in this install
ServeProtocol = Literal["openpi", "diyrobot-tcp"]  # kinrt-edge serve (kinrt_edge/serving/serve.py PROTOCOLS)
ServeUnits = Literal["rad", "deg"]  # kinrt-edge serve --units (kinrt_edge/serving/request.py UNITS)


# One flag per ChunkExecution field, for every command that executes chunks (`run`, `eval`): field -> (type, option).
CHUNK_FLAGS: dict[str, tuple[type, Callable[[], Any]]] = {
    "actions_per_chunk": (
        int,
        lambda: typer.Option(
            DEFAULT_CHUNKS.actions_per_chunk, min=MINIMUM["actions_per_chunk"], help="Actions executed from each chunk before switching."
        ),
    ),
    "delay": (
        int,
        lambda: typer.Option(
            DEFAULT_CHUNKS.delay,
            min=MINIMUM["delay"],
            help="Inference delay in control ticks: the next chunk is computed from an observation this many ticks before the "
            "switch. Sim without pacing (--fast, eval): imposed exactly, so slow hardware is studied deterministically. "
            "Real time: the start value, then the measured latency's p95 plus a tick.",
        ),
    ),
    "rtc": (
        Optional[bool],
        lambda: typer.Option(
            DEFAULT_CHUNKS.rtc,
            "--rtc/--no-rtc",
            help="Real-time chunking: the next chunk continues the actions run during the delay (bundles that take them). "
            "Default: on for a model trained with --rtc-max-delay; --rtc inpaints them into any other.",
        ),
    ),
    "synchronous": (
        bool,
        lambda: typer.Option(DEFAULT_CHUNKS.synchronous, "--synchronous", help="Hold still at each switch until the next chunk is there."),
    ),
    "crossfade": (
        int,
        lambda: typer.Option(
            DEFAULT_CHUNKS.crossfade,
            "--crossfade",
            min=MINIMUM["crossfade"],
            help="Blend each new chunk into the running one over this many ticks after the switch, at most the actions "
            "per chunk (0: switch at once; not with --synchronous).",
        ),
    ),
    "adaptive_delay": (
        Optional[bool],
        lambda: typer.Option(
            DEFAULT_CHUNKS.adaptive_delay,
            "--adaptive-delay/--fixed-delay",
            help="Real time: re-estimate the delay from the measured latency after every chunk (default: on in real time, "
            "unless --synchronous); --fixed-delay keeps --delay throughout.",
        ),
    ),
}


def flag_group(param: str, flags: dict[str, tuple[Any, Callable[[], Any]]], build: Callable[..., Any]):
    """A decorator: the command's parameter ``param`` becomes one flag per entry of ``flags`` (parameter name ->
    (type, typer option)), listed in --help where ``param`` stood, and the command is called with
    ``param=build(**their values)``: one object (or dict) for a group of options instead of a parameter each."""

    def decorate(command):
        signature = inspect.signature(command, eval_str=True)
        params = []
        for p in signature.parameters.values():
            if p.name != param:
                params.append(p)
                continue
            for name, (kind, option) in flags.items():
                params.append(inspect.Parameter(name, inspect.Parameter.POSITIONAL_OR_KEYWORD, default=option(), annotation=kind))

        @functools.wraps(command)
        def wrapper(**kwargs):
            group = build(**{name: kwargs.pop(name) for name in flags})
            return command(**kwargs, **{param: group})

        wrapper.__signature__ = signature.replace(parameters=params)
        wrapper.__annotations__ = {p.name: p.annotation for p in params}
        return wrapper

    return decorate


def chunk_execution_flags(command):
    """Give ``command`` the chunk-execution flags in place of its ``chunks`` parameter, and call it with the one
    ChunkExecution they make (its range errors print as one line under `clear_errors`). Refuses, at import, a field
    without a flag, so a new option cannot be left off the CLI."""
    names = [f.name for f in fields(ChunkExecution)]
    if set(names) != set(CHUNK_FLAGS):
        raise TypeError(f"CHUNK_FLAGS {sorted(CHUNK_FLAGS)} must name every ChunkExecution field {sorted(names)}")
    return flag_group("chunks", {name: CHUNK_FLAGS[name] for name in names}, ChunkExecution)(command)
