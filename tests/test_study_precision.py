"""`python -m studies precision`: int8 variants compared with fp32 on synthetic observations and on real frames."""

from __future__ import annotations

import numpy as np
import pytest

import export.quantize as quantize
from studies.optimizations.precision import main, study_precision


@pytest.fixture(scope="module")
def report(tiny_bundle, held_out_demos):
    return study_precision(tiny_bundle, held_out_demos, samples=4, variants=("int8", "int8-8bit-experts", "static-experts"))


def test_every_variant_is_compared_on_both_sets(report):
    assert list(report["variants"]) == ["int8", "int8-8bit-experts", "static-experts"]
    for name, sets in report["variants"].items():
        assert set(sets) == {"synthetic", "frames"}, name
        for figures in sets.values():
            assert figures["samples"] == 4 and 0.0 <= figures["router_agreement"] <= 1.0
            assert 0.0 < figures["max_abs_err_pct_range"] < 100.0, (name, figures)  # quantized: never exact, never wild
        assert sets["synthetic"]["max_abs_err_pct_range"] != sets["frames"]["max_abs_err_pct_range"], name


def test_int8_in_the_experts_only_leaves_the_router_alone(report):
    # the prefix (and with it the router) is fp32 in that variant, so the choices are fp32's on every observation
    assert report["variants"]["int8-8bit-experts"]["frames"]["router_agreement"] == 1.0
    assert report["variants"]["static-experts"]["synthetic"]["router_agreement"] == 1.0


def test_margins_are_probability_gaps(report):
    for margins in report["margins"].values():
        assert 0.0 <= margins["min"] <= margins["p5"] <= margins["p50"] <= 1.0


def test_command_writes_the_report_and_refuses_unknown_variants(tiny_bundle, held_out_demos, tmp_path, capsys):
    out = tmp_path / "precision.json"
    main(
        [
            str(tiny_bundle),
            "--data",
            str(held_out_demos),
            "--samples",
            "2",
            "--variants",
            "int8-weights,int8-blocks,int8-tokens,int8-tokens-everywhere",
            "--json",
            str(out),
        ]
    )
    import json

    written = json.loads(out.read_text())
    assert list(written["variants"]) == ["int8-weights", "int8-blocks", "int8-tokens", "int8-tokens-everywhere"]
    errors = {name: sets["frames"]["max_abs_err"] for name, sets in written["variants"].items()}
    assert all(np.isfinite(e) for e in errors.values()), errors
    # the two differ only in the prefix's MatMulNBits compute (int8 per block in int8-blocks), so their actions differ;
    # the exporter's accuracy levels are back once the study is done
    assert errors["int8-blocks"] != errors["int8-weights"]
    assert quantize.ACCURACY_LEVEL == {"prefix": 1, "expert": 4}
    # per-token int8 in the expert graphs too changes the actions again; the exporter's choice is back afterwards
    assert errors["int8-tokens-everywhere"] != errors["int8-tokens"] and quantize.PER_TOKEN_GRAPHS == ("prefix",)
    with pytest.raises(SystemExit):
        main([str(tiny_bundle), "--data", str(held_out_demos), "--variants", "int2"])
    assert "unknown variant(s) int2" in capsys.readouterr().err


def test_speed_study_times_fp32_and_each_variant_in_one_run(tiny_bundle, tmp_path, capsys):
    from studies.optimizations.precision_speed import main as speed_main

    out = tmp_path / "speed.json"
    speed_main([str(tiny_bundle), "--variants", "int8,int8-blocks", "--rounds", "2", "--json", str(out)])
    import json

    written = json.loads(out.read_text())
    assert list(written["ms"]) == ["fp32", "int8", "int8-blocks"] and written["ratio_vs_fp32"]["fp32"] == 1.0
    assert all(r > 0 and np.isfinite(r) for r in written["ratio_vs_fp32"].values())
    assert all(ms["n"] == 2 and ms["stages_p50"]["denoise"] > 0 for ms in written["ms"].values())
    with pytest.raises(SystemExit):
        speed_main([str(tiny_bundle), "--variants", "static"])
    assert "unknown variant(s) static" in capsys.readouterr().err
