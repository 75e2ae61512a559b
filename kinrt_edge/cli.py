"""The `kinrt-edge` command line (typer).

Each command is a thin wrapper: parse options, call the module that owns the
work, print with rich, turn a KinRTError into one clear message and exit 1.
Training-side commands import `export` (torch) lazily inside the command so
the edge install never needs it.
"""

from __future__ import annotations

import functools
import sys

import typer
from rich.console import Console

from kinrt_edge.errors import KinRTError

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__.splitlines()[0])
console = Console(stderr=True)


def clear_errors(fn):
    """Print a KinRTError as one line and exit 1 instead of a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except KinRTError as err:
            console.print(f"[bold red]error:[/] {err}")
            raise typer.Exit(1) from None

    return wrapper


def main() -> None:  # python -m kinrt_edge.cli
    app()


if __name__ == "__main__":
    sys.exit(main())
