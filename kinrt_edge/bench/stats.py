"""Latency summaries and the ratios between backends."""

from __future__ import annotations

import numpy as np

PERCENTILES = (50, 95, 99)


def summary(values_ms: list[float]) -> dict:
    """p50/p95/p99 (linear interpolation), mean, min and the sample count of a list of milliseconds."""
    v = np.asarray(values_ms, dtype=np.float64)
    out = {f"p{p}": float(np.percentile(v, p)) for p in PERCENTILES}
    return {**out, "mean": float(v.mean()), "min": float(v.min()), "n": int(v.size)}


def ratio(slow: float, fast: float) -> float:
    """How many times `fast` is faster than `slow`: slow / fast."""
    return slow / fast


def backend_ratios(backends: dict[str, dict], order: list[str], keys=("e2e", "prefix", "denoise")) -> dict[str, dict]:
    """For each pair a before b in `order` ("the slower-expected first"): a's p50 / b's p50 per key.

    ``ratios["torch/ort"]["e2e_p50"] == backends["torch"]["e2e_ms"]["p50"] / backends["ort"]["e2e_ms"]["p50"]``.
    """
    names = [n for n in order if n in backends]
    out = {}
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            pair = {}
            for key in keys:
                pa, pb = _p50(backends[a], key), _p50(backends[b], key)
                if pa is not None and pb is not None:
                    pair[f"{key}_p50"] = ratio(pa, pb)
            out[f"{a}/{b}"] = pair
    return out


def _p50(backend: dict, key: str) -> float | None:
    if key == "e2e":
        return backend["e2e_ms"]["p50"]
    stage = backend["stages"].get(key)
    return None if stage is None else stage["p50"]
