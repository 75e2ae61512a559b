"""The episode progress bar of `run --sim` and `eval` (kinrt_edge/sim/progress.py): on a terminal, quiet elsewhere."""

import io
import re

from rich.console import Console

from kinrt_edge.sim.progress import episode_bar


def test_the_bar_shows_done_total_and_eta_on_a_terminal():
    out = io.StringIO()
    console = Console(file=out, force_terminal=True, width=120)
    with episode_bar(console, 3, "eval bundle") as advance:
        for seed in range(3):
            console.print(f"pick_box seed {seed}: success")  # the episode lines still print, above the bar
            advance(f"seed {seed} done")
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", out.getvalue())  # without the terminal's colour and cursor codes
    assert "eval bundle" in text and "3/3" in text and "ETA" in text
    assert all(f"pick_box seed {s}: success" in text for s in range(3))


def test_no_bar_in_logs_pipes_or_for_one_episode():
    piped = Console(file=io.StringIO())  # not a terminal: CI logs, tests, `| tee`
    with episode_bar(piped, 5, "run --sim") as advance:
        advance("x")
    assert piped.file.getvalue() == ""
    terminal = Console(file=io.StringIO(), force_terminal=True)
    with episode_bar(terminal, 1, "run --sim") as advance:
        advance("x")
    assert terminal.file.getvalue() == ""
