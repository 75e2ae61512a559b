"""The offline real-time-chunking study: the demonstrator's next actions committed, the free ones scored after them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from studies.rtc_offline import main, study


def test_committing_the_recorded_actions_changes_the_free_ones_and_d0_is_the_plain_chunk(tiny_bundle, held_out_demos):
    report = study([tiny_bundle], held_out_demos, frames=4, delays=(0, 3), window=4)
    rows = report["bundles"][str(tiny_bundle)]["delays"]
    assert rows["0"]["mse"] == rows["0"]["uncommitted_mse"]  # nothing committed: the same chunk, the same stretch
    assert rows["3"]["mse"] != rows["3"]["uncommitted_mse"]  # the graphs inpaint what was committed
    assert all(r["frames"] == 4 and np.isfinite(r["mse"]) and r["mse"] > 0 for r in rows.values())


def test_the_command_writes_json_and_refuses_a_window_past_the_horizon(tiny_bundle, held_out_demos, tmp_path, capsys):
    out = tmp_path / "offline.json"
    main([str(tiny_bundle), "--data", str(held_out_demos), "--frames", "2", "--delays", "0,1", "--window", "2", "--json", str(out)])
    assert json.loads(out.read_text())["delays"] == [0, 1]
    with pytest.raises(SystemExit):
        main([str(tiny_bundle), "--data", str(held_out_demos), "--frames", "2", "--delays", "0,45", "--window", "10"])
    assert "exceeds the horizon" in capsys.readouterr().err
