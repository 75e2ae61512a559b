"""The delay study runs every method it can at every delay on the real sim and plots success against the delay."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from studies.delay_study import Cell, cells, main

BEFORE_RTC = Path(__file__).parent / "fixtures" / "bundle_before_rtc" / "bundle"


def test_only_cells_the_executor_can_run_are_made():
    made = cells(["async"], [0, 5, 10, 20], [10, 25], horizon=50)
    assert [(c.delay, c.actions_per_chunk) for c in made] == [(0, 10), (5, 10), (0, 25), (5, 25), (10, 25), (20, 25)]
    assert Cell("async", 5, 10).name == "async_d5_s10"


def test_a_small_study_reports_each_cell_and_plots(tiny_bundle, tmp_path):
    main(
        [
            "--plain", str(tiny_bundle), "--task", "pick_box", "--episodes", "1", "--delays", "0,3,8", "--chunks", "6",
            "--max-steps", "40", "--jobs", "2", "--crossfade", "2", "--out", str(tmp_path / "runs"), "--json", str(tmp_path / "d.json"),
            "--plot", str(tmp_path / "d.png"),
        ]
    )  # fmt: skip
    report = json.loads((tmp_path / "d.json").read_text())
    got = {(r["cell"]["method"], r["cell"]["delay"]) for r in report["cells"]}
    assert got == {(m, d) for m in ("synchronous", "async", "async+inpaint") for d in (0, 3)}  # d=8 >= S=6: not runnable
    by = {(r["cell"]["method"], r["cell"]["delay"]): r for r in report["cells"]}
    assert by[("async+inpaint", 3)]["committed_chunks"] > 0  # the tiny bundle's graphs inpaint
    assert by[("async", 3)]["committed_chunks"] == by[("synchronous", 3)]["committed_chunks"] == 0
    assert all(r["episodes"] == 1 and 0.0 <= r["average_success"] <= 1.0 for r in report["cells"])
    recorded = {r["cell"]["method"]: r["chunk_execution"] for r in report["cells"]}  # each cell's options, whole
    assert {m: c["crossfade"] for m, c in recorded.items()} == {"synchronous": 0, "async": 2, "async+inpaint": 2}
    assert {m: c["rtc"] for m, c in recorded.items()} == {"synchronous": False, "async": False, "async+inpaint": True}
    assert report["chunk_execution"]["crossfade"] == 2
    assert all(r["max_jump_policy"] > 0 for r in report["cells"])
    assert (tmp_path / "d.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_bundle_from_before_rtc_gets_no_inpainting_rows_and_is_no_rtc_model(tmp_path, capsys):
    before = BEFORE_RTC
    with pytest.raises(SystemExit):  # argparse's error: the --rtc bundle must be a prefix-conditioned model
        main(["--plain", str(before), "--rtc", str(before), "--methods", "async"])
    assert "not a model trained with --rtc-max-delay" in capsys.readouterr().err
    main(
        [
            "--plain", str(before), "--task", "press_button", "--episodes", "1", "--delays", "2", "--chunks", "5",
            "--methods", "async,async+inpaint", "--max-steps", "12", "--jobs", "1", "--out", str(tmp_path / "runs"),
            "--json", str(tmp_path / "d.json"),
        ]
    )  # fmt: skip
    assert "no async+inpaint rows" in capsys.readouterr().out
    assert [r["cell"]["method"] for r in json.loads((tmp_path / "d.json").read_text())["cells"]] == ["async"]
