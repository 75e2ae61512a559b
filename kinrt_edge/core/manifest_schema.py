"""The JSON Schema of `manifest.json` (format version 2). The tests validate every exported and quantized bundle
against it; `Manifest.from_dict` is the runtime's own check (the edge install has no jsonschema). `task_prompts`, `rtc`,
`units` and `start_pose` (manifest.OPTIONAL) are not required: bundles exported before them lack them."""

from __future__ import annotations

from kinrt_edge.core.graph_io import (
    DTYPES,
    EXPERT_INDEX_INPUT,
    EXPERT_INPUTS,
    EXPERT_OUTPUTS,
    LEGACY_EXPERT_INPUTS,
    PREFIX_INPUTS,
    PREFIX_OUTPUTS,
    STATE_INPUT,
)
from kinrt_edge.core.manifest import FORMAT_VERSION, KIND, QUANTIZATIONS, REQUIRED, RTC_METHODS, UNITS
from kinrt_edge.core.paligemma_tokenizer import FORMATS as PALIGEMMA_FORMATS
from kinrt_edge.core.paligemma_tokenizer import TYPE as PALIGEMMA_TYPE
from kinrt_edge.core.tokenizer import TYPE as WORD_TYPE

_FILE_NAME = {"type": "string", "pattern": r"^[^/\\]+$", "not": {"enum": [".", ".."]}}
_FLOATS = {"type": "array", "items": {"type": "number"}, "minItems": 1}
_STATS = {
    "type": "object",
    "required": ["mean", "std", "q01", "q99"],
    "additionalProperties": False,
    "properties": {k: _FLOATS for k in ("mean", "std", "q01", "q99")},
}


def _tensor(names: list[str] | None = None) -> dict:
    name = {"enum": names} if names else {"type": "string"}
    return {
        "type": "object",
        "required": ["name", "shape", "dtype"],
        "additionalProperties": False,
        "properties": {
            "name": name,
            "shape": {"type": "array", "items": {"type": "integer", "minimum": 1}},
            "dtype": {"enum": list(DTYPES)},
        },
    }


def _graph(inputs: list[str], outputs: list[str]) -> dict:
    """A graph whose inputs and outputs are exactly these names, in this order."""
    io = lambda names: {"type": "array", "prefixItems": [_tensor([n]) for n in names], "items": False, "minItems": len(names)}
    return {
        "type": "object",
        "required": ["file", "inputs", "outputs"],
        "additionalProperties": False,
        "properties": {"file": _FILE_NAME, "inputs": io(inputs), "outputs": io(outputs)},
    }


SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "kinrt-edge bundle manifest",
    "type": "object",
    "additionalProperties": False,
    "required": list(REQUIRED),
    "properties": {
        "kind": {"const": KIND},
        "format_version": {"const": FORMAT_VERSION},
        "created": {"type": "string"},
        "config": {
            "type": "object",
            "required": [
                "horizon",
                "action_dim",
                "camera_names",
                "image_size",
                "max_tokens",
                "state_mode",
                "norm_mode",
                "action_mode",
                "control_hz",
            ],
        },
        "steps": {"type": "integer", "minimum": 1},
        "joint_names": {"type": "array", "items": {"type": "string"}, "minItems": 1, "uniqueItems": True},
        "delta_mask": {"type": "array", "items": {"type": "boolean"}, "minItems": 1},
        "norm_stats": {
            "type": "object",
            "required": ["state", "actions"],
            "additionalProperties": False,
            "properties": {"state": _STATS, "actions": _STATS},
        },
        # the word-level tokenizer (its word list inline) or SentencePiece (its model file in the bundle, listed in files)
        "tokenizer": {
            "oneOf": [
                {"type": "object", "required": ["type", "words"], "properties": {"type": {"const": WORD_TYPE}}},
                {
                    "type": "object",
                    "required": ["type", "file", "format", "vocab_size", "sha256"],
                    "additionalProperties": False,
                    "properties": {
                        "type": {"const": PALIGEMMA_TYPE},
                        "file": _FILE_NAME,
                        "format": {"enum": list(PALIGEMMA_FORMATS)},
                        "vocab_size": {"type": "integer", "minimum": 1},
                        "sha256": {"type": "string", "pattern": "^[0-9a-f]{64}$"},
                    },
                },
            ]
        },
        "graphs": {
            "type": "object",
            "required": ["prefix", "experts"],
            "additionalProperties": False,
            "properties": {
                # the four observation inputs, plus `state` when the model reads it as one token (tied below)
                "prefix": {
                    "oneOf": [
                        _graph(list(PREFIX_INPUTS), list(PREFIX_OUTPUTS)),
                        _graph([*PREFIX_INPUTS, STATE_INPUT], list(PREFIX_OUTPUTS)),
                    ]
                },
                "experts": {
                    "type": "array",
                    "minItems": 1,
                    "items": {"oneOf": [_graph(list(names), list(EXPERT_OUTPUTS)) for names in (EXPERT_INPUTS, LEGACY_EXPERT_INPUTS)]},
                },
                # optional: every expert in one graph, an `expert` input picking one (export/merged_experts.py)
                "merged_experts": {
                    "oneOf": [_graph([*names, EXPERT_INDEX_INPUT], list(EXPERT_OUTPUTS)) for names in (EXPERT_INPUTS, LEGACY_EXPERT_INPUTS)]
                },
            },
        },
        "weight_sharing": {"type": "object"},
        "quantization": {"enum": [None, *QUANTIZATIONS]},
        "quantization_details": {"type": ["object", "null"]},
        "parity": {"type": "object"},
        "fidelity": {"type": ["object", "null"]},
        "checkpoint_extra": {"type": "object"},
        # task name -> the prompt the model was trained with for it; null: unknown
        "task_prompts": {
            "type": ["object", "null"],
            "propertyNames": {"minLength": 1},
            "additionalProperties": {"type": "string", "pattern": r"\S"},
        },
        "rtc": {
            "type": ["object", "null"],
            "required": ["method", "max_delay"],
            "additionalProperties": False,
            "properties": {"method": {"enum": list(RTC_METHODS)}, "max_delay": {"type": "integer", "minimum": 0}},
        },
        # of state, actions and their norm stats; absent: rad (kinrt_edge/core/units.py)
        "units": {"enum": list(UNITS)},
        # the demonstrations' mean first state, in `units`: where run --robot brings the arms first
        "start_pose": {"type": ["array", "null"], "items": {"type": "number"}},
        "files": {
            "type": "object",
            "minProperties": 1,
            "propertyNames": _FILE_NAME,
            "additionalProperties": {
                "type": "object",
                "required": ["sha256", "bytes"],
                "additionalProperties": False,
                "properties": {"sha256": {"type": "string", "pattern": "^[0-9a-f]{64}$"}, "bytes": {"type": "integer", "minimum": 0}},
            },
        },
    },
    # `state` is a prefix input exactly when the model reads the state as one projected token
    "if": {"properties": {"config": {"properties": {"state_mode": {"const": "linear"}}}}},
    "then": {"properties": {"graphs": {"properties": {"prefix": {"properties": {"inputs": {"minItems": 5}}}}}}},
    "else": {"properties": {"graphs": {"properties": {"prefix": {"properties": {"inputs": {"maxItems": 4}}}}}}},
}


def validate(manifest: dict) -> None:
    """Raise jsonschema.ValidationError if `manifest` does not follow SCHEMA (needs the jsonschema package: tests only)."""
    import jsonschema

    jsonschema.validate(manifest, SCHEMA, cls=jsonschema.Draft202012Validator)
