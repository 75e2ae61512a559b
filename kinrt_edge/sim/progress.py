"""The episode progress bar of `run --sim` and `eval`: done/total, elapsed and ETA (rich.progress).

Shown only on an interactive console and for more than one episode; logs and tests (not a terminal) get the
per-episode lines alone, unchanged."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


@contextmanager
def episode_bar(console: Console, total: int, label: str) -> Iterator[Callable[[str], None]]:
    """Yields ``advance(text)``: one episode done, ``text`` says what runs next."""
    if total < 2 or not console.is_terminal:
        yield lambda text: None
        return
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("ETA"))
    with Progress(*columns, TimeRemainingColumn(), TextColumn("{task.fields[next]}"), console=console) as bar:
        job = bar.add_task(label, total=total, next="")
        yield lambda text: bar.update(job, advance=1, next=text)
