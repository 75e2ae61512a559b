"""The real-time-chunking graph bench runs every bundle's expert graph at each delay it takes, on one shared prefix."""

from __future__ import annotations

from pathlib import Path

import pytest

from export.checkpoint import random_checkpoint, save_checkpoint
from export.exporter import export_bundle
from studies import rtc_graphs

BEFORE_RTC = Path(__file__).parent / "fixtures" / "bundle_before_rtc" / "bundle"


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    folder = tmp_path_factory.mktemp("rtc_bench")
    out = {}
    for name, max_delay in (("plain", 0), ("rtc", 6)):
        save_checkpoint(random_checkpoint("tiny", seed=3, rtc_max_delay=max_delay), folder / f"{name}.pt")
        export_bundle(folder / f"{name}.pt", folder / name, steps=2, parity_count=1)
        out[name] = folder / name
    return out


def test_each_bundle_is_timed_at_the_delays_it_takes(bundles, tmp_path):
    report = rtc_graphs.main(
        [str(bundles["plain"]), str(bundles["rtc"]), str(BEFORE_RTC), "--delays", "0,4,9", "--iters", "3", "--warmup", "1"]
    )
    # 9 > the RTC model's max delay (6) and the plain model's (0 for prefix conditioning, the horizon's for inpainting)
    assert "legacy d=0" in report and not any(k.startswith("legacy d=4") for k in report)
    assert {"rtc d=0", "rtc d=4"} <= set(report) and "rtc d=9" not in report
    assert report["plain d=0"]["ratio_to_plain_d0"] == pytest.approx(1.0)
    assert report["rtc d=4"]["method"] == "prefix_conditioning" and report["legacy d=0"]["method"] is None
    assert all(r["n"] == 3 and r["p50"] > 0 for r in report.values())
