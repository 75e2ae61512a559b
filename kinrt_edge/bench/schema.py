"""The JSON schema of `kinrt-edge bench --json` (version 2). BENCHMARKS.md documents each field.

All times are milliseconds, memory MiB, rates GFLOP/s. Ratios are quotients of the reported
p50 figures: ratios["a/b"]["e2e_p50"] = backends[a].e2e_ms.p50 / backends[b].e2e_ms.p50
(how many times faster b is than a).

stages.safety (when the model commands the robot's 14 joints): SafetyLayer.check on each timed chunk,
timed on its own after the inference; it is not part of e2e_ms. safety_rejected: how many of those
chunks the layer rejected (a rejection is cheap: read the figure with it). settings.safety: how the
chunks were checked.

Version 2 (version 1 plus): torch runs under several thread policies in one run (torch_policies); backends.torch
is the fastest of them by end-to-end p50 (backends.torch.torch_policy names it), so ratios["torch/..."] are
against torch at its best; torch_policies.variants.<policy> holds each policy's figures and ratios beside it.

Backend names: torch, ort (fp32), ort-int8 (dynamic int8) and, with `--quantize METHOD`, ort-METHOD for the other
methods of `export --quantize` (same fields as ort-int8's; fidelity against ort; ratios["ort/ort-METHOD"]). A
compatible addition to version 2: the report's shape is unchanged.
"""

from __future__ import annotations

import re

from kinrt_edge.core.manifest import QUANTIZATIONS

_PCT = {
    "type": "object",
    "required": ["p50", "p95", "p99", "mean", "min", "n"],
    "properties": {k: {"type": "number", "minimum": 0} for k in ("p50", "p95", "p99", "mean", "min")}
    | {"n": {"type": "integer", "minimum": 1}},
}
_NUM = {"type": "number", "minimum": 0}
# torch, ort, and ort-METHOD for each quantization method (ort-int8: int8's; `bench --quantize METHOD` adds the others)
_NAME = "(torch|ort" + "".join(f"|ort-{re.escape(m)}" for m in QUANTIZATIONS) + ")"
_BACKEND_NAME = {"type": "string", "pattern": f"^{_NAME}$"}
_TORCH_POLICY = {"enum": ["passive", "default", "single"]}
_RATIOS = {
    "type": "object",
    "patternProperties": {
        f"^{_NAME}/{_NAME}$": {
            "type": "object",
            "required": ["e2e_p50"],
            "additionalProperties": {"type": "number", "exclusiveMinimum": 0},
        }
    },
    "additionalProperties": False,
}
_STAGES = {
    "type": "object",
    "required": ["preprocess", "prefix", "route", "denoise", "denoise_per_step", "postprocess"],
    "properties": {"safety": _PCT},
    "additionalProperties": _PCT,
}

SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "kinrt-edge bench report",
    "type": "object",
    "required": [
        "schema_version",
        "machine",
        "settings",
        "model",
        "sgemm_peak_gflops",
        "backends",
        "ratios",
        "fidelity",
        "prefix_fraction_of_peak",
        "denoise_step_fraction_of_peak",
        "per_layer",
    ],
    "properties": {
        "schema_version": {"const": 2},
        "machine": {"type": "object", "required": ["cpu", "logical_cpus", "onnxruntime", "date", "load_average"]},
        "settings": {
            "type": "object",
            "required": ["threads", "iters", "warmup", "steps", "backends", "fidelity_samples"],
            "properties": {"backends": {"type": "array", "items": _BACKEND_NAME, "minItems": 1}, "safety": {"type": "string"}},
        },
        "model": {
            "type": "object",
            "required": ["config", "flops"],
            "properties": {"flops": {"type": "object", "required": ["prefix", "denoise_step", "counted"]}},
        },
        "sgemm_peak_gflops": {"type": "number", "exclusiveMinimum": 0},
        "sgemm_runs": {"type": "array", "items": {"type": "object", "required": ["gflops", "size", "threads"]}},
        "backends": {
            "type": "object",
            "minProperties": 1,
            "propertyNames": _BACKEND_NAME,
            "additionalProperties": {
                "type": "object",
                "required": [
                    "e2e_ms",
                    "stages",
                    "prefix_gflops",
                    "prefix_fraction_of_peak",
                    "denoise_step_gflops",
                    "denoise_step_fraction_of_peak",
                ],
                "properties": {
                    "e2e_ms": _PCT,
                    "stages": _STAGES,
                    "torch_policy": _TORCH_POLICY,
                    "safety_rejected": {"type": "integer", "minimum": 0},
                    "cold_start_ms": _NUM,
                    "peak_rss_mb": _NUM,
                    "prefix_gflops": _NUM,
                    "prefix_fraction_of_peak": _NUM,
                    "denoise_step_gflops": _NUM,
                    "denoise_step_fraction_of_peak": _NUM,
                },
            },
        },
        "ratios": _RATIOS,
        "torch_policies": {
            "type": "object",
            "required": ["measured", "best", "chosen_by", "variants"],
            "properties": {
                "measured": {"type": "array", "items": _TORCH_POLICY, "minItems": 1, "uniqueItems": True},
                "best": _TORCH_POLICY,
                "chosen_by": {"type": "string"},
                "variants": {
                    "type": "object",
                    "minProperties": 1,
                    "propertyNames": _TORCH_POLICY,
                    "additionalProperties": {
                        "type": "object",
                        "required": ["env", "threads", "child", "e2e_ms", "stages", "ratios"],
                        "properties": {
                            "env": {"type": "object", "additionalProperties": {"type": "string"}},
                            "threads": {"type": "integer", "minimum": 1},
                            "child": {"type": "object", "required": ["torch_threads", "omp_wait_policy", "pid"]},
                            "e2e_ms": _PCT,
                            "stages": _STAGES,
                            "ratios": _RATIOS,
                            "max_abs_diff_vs_best": _NUM,
                        },
                    },
                },
            },
        },
        "prefix_fraction_of_peak": _NUM,
        "denoise_step_fraction_of_peak": _NUM,
        "rss_mb": {
            "type": "object",
            "required": ["one_expert", "all_experts", "all_over_one", "baseline"],
            "properties": {k: _NUM for k in ("one_expert", "all_experts", "all_over_one", "baseline")},
        },
        "fidelity": {
            "type": "object",
            "propertyNames": _BACKEND_NAME,
            "additionalProperties": {
                "type": "object",
                "required": ["reference", "samples", "max_abs_err", "max_abs_err_pct_range", "router_agreement"],
                "properties": {
                    "reference": _BACKEND_NAME,
                    "samples": {"type": "integer", "minimum": 1},
                    "max_abs_err": _NUM,
                    "max_abs_err_pct_range": _NUM,
                    "router_agreement": {"type": "number", "minimum": 0, "maximum": 1},
                },
            },
        },
        "per_layer": {"type": "object", "additionalProperties": {"type": "object", "required": ["prefix_ms", "denoise_step_ms"]}},
        "extrapolated": {"type": "object", "required": ["depth", "vit_depth", "method", "backends"]},
    },
    # a report with torch says which thread policy its torch figures are, and shows the others
    "if": {"required": ["backends"], "properties": {"backends": {"required": ["torch"]}}},
    "then": {"required": ["torch_policies"], "properties": {"backends": {"properties": {"torch": {"required": ["torch_policy"]}}}}},
}


def validate(report: dict) -> None:
    """Raise jsonschema.ValidationError if `report` does not follow SCHEMA (needs the jsonschema package)."""
    import jsonschema

    jsonschema.validate(report, SCHEMA, cls=jsonschema.Draft202012Validator)
