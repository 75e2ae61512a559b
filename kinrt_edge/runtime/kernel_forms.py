"""The integer product form a quantized bundle runs in on this CPU: one stored form, the kernel form picked at load.

An int8-tokens bundle stores its weights once, as u8 with zero point 128 (export/per_token.py; every bundle exported so
far loads unchanged, and the CPUs without VNNI need no rewrite at all). At load the runtime picks, by the probe of
integer_kernels.py, the form this CPU computes exactly and fastest:

  unsigned  u8 x u8, weights as stored (zero point 128): exact everywhere MLAS runs.
  signed    u8 x s8, weights w - 128 as int8 (zero point 0): exact and ~2x faster where u8 x s8 runs on VNNI or AMX;
            inexact (saturated int16 pair sums) on AVX2 without VNNI, so it is never picked, nor forced, there.

The signed form is the stored graph rewritten in memory before its session is made: each MatMulIntegerToFloat's
weight W_u8 becomes Cast(Cast(W_u8, int32) - 128, int8), and its weight zero point is dropped (0). ONNX Runtime
folds those constant nodes into an int8 initializer while it optimizes the graph, before its kernels pack the
weights, so no weight bytes pass through Python and the external data stays where it is. Every value is integer
and in range, so the products, and so the actions, are bit-identical to the unsigned form's where both are exact.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from kinrt_edge.core.errors import ConfigError
from kinrt_edge.runtime import integer_kernels
from kinrt_edge.runtime import onnx_wire as w

UNSIGNED, SIGNED = "unsigned", "signed"
FORMS = {UNSIGNED: integer_kernels.UNSIGNED_PRODUCT, SIGNED: integer_kernels.SIGNED_PRODUCT}
# The quantization methods whose graphs hold u8 x u8 MatMulIntegerToFloat products (export --quantize).
METHODS = ("int8-tokens",)
FORM_ENV = "KINRT_EDGE_INTEGER_FORM"  # force a form (a comparison on one machine); refused where it is not exact
# The signed form is picked only when the probe finds it at least this much faster: it costs a rewrite at load, and
# where both forms are one kernel (ARM64 UDOT / I8MM) the probe's few-millisecond timings differ by noise alone.
SIGNED_MIN_SPEEDUP = 1.1
ZERO_POINT = 128


@dataclass(frozen=True)
class FormChoice:
    form: str  # UNSIGNED or SIGNED
    reason: str
    probe: dict  # integer_kernels.probe()'s result

    def describe(self) -> str:
        return f"{self.form} ({FORMS[self.form]}): {self.reason}"


def choose(probe: dict, forced: str | None = None) -> FormChoice:
    """The form for a CPU with this probe result; ``forced`` (or $KINRT_EDGE_INTEGER_FORM) picks one the probe found exact."""
    products, flags = probe["products"], ", ".join(probe.get("flags") or []) or "none of " + "/".join(integer_kernels.KERNEL_FLAGS)
    unsigned, signed = products[integer_kernels.UNSIGNED_PRODUCT], products[integer_kernels.SIGNED_PRODUCT]
    exact = {UNSIGNED: unsigned["max_abs_error"] == 0, SIGNED: signed["max_abs_error"] == 0}
    speedup = unsigned["best_ms"] / signed["best_ms"]
    measured = (
        f"probe: u8 x s8 max error {signed['max_abs_error']} against int64, {speedup:.2f}x the speed of u8 x u8 "
        f"(max error {unsigned['max_abs_error']}); CPU flags: {flags}"
    )
    by = "integer_form" if forced else FORM_ENV
    forced = forced or os.environ.get(FORM_ENV) or None
    if forced is not None:
        if forced not in FORMS:
            raise ConfigError(f"{by}={forced!r}: choose one of {', '.join(FORMS)} (or none: the probe picks)")
        if not exact[forced]:
            raise ConfigError(f"{by}={forced}: this CPU does not compute {FORMS[forced]} exactly ({measured}); choose {UNSIGNED} or none")
        return FormChoice(forced, f"forced by {by}={forced} ({measured})", probe)
    if exact[SIGNED] and (speedup >= SIGNED_MIN_SPEEDUP or not exact[UNSIGNED]):
        return FormChoice(SIGNED, f"u8 x s8 is exact and faster here ({measured})", probe)
    why = "u8 x s8 is not exact here" if not exact[SIGNED] else "u8 x s8 is exact but not faster here"
    return FormChoice(UNSIGNED, f"{why} ({measured})", probe)


def pick(method: str | None, forced: str | None = None, probe: dict | None = None) -> FormChoice | None:
    """The form for a bundle quantized by ``method`` (None: no integer products to choose for). ``probe``: a probe
    result to decide by instead of this machine's (integer_kernels.probe(), cached)."""
    if method not in METHODS:
        return None
    return choose(integer_kernels.probe() if probe is None else probe, forced)


def signed_weights(model: bytes) -> tuple[bytes, int]:
    """A serialized ModelProto with each u8 x u8 MatMulIntegerToFloat (weights u8 with zero point 128) made u8 x s8
    (see the module doc): (the new model, how many products changed). A graph without such products comes back as is."""
    fields = w.parse(model)
    at = next((i for i, (n, _, _) in enumerate(fields) if n == w.MODEL_GRAPH), None)
    if at is None:
        return model, 0
    graph = w.parse(fields[at][2])
    tensors = {}
    for n, _, v in graph:
        if n == w.GRAPH_INITIALIZER:
            t = w.parse(v)
            tensors[bytes(w.first(t, w.TENSOR_NAME, b"")).decode()] = t
    names = {*tensors, *(o for n, _, v in graph if n == w.GRAPH_NODE for o in w.strings(w.parse(v), w.NODE_OUTPUT))}

    def unsigned_weight(name: str) -> bool:
        return name in tensors and w.first(tensors[name], w.TENSOR_DATA_TYPE) == w.UINT8

    def zero_point_128(name: str) -> bool:
        values = w.tensor_array(tensors[name]) if name in tensors else None
        return values is not None and values.dtype == np.uint8 and values.size > 0 and bool((values == ZERO_POINT).all())

    offset = "kernel_forms.zero_point_i32"
    while offset in names:
        offset += "_"
    converted: dict[str, str] = {}  # u8 weight -> its int8 value's name
    new_nodes, out, changed = [], [], 0
    for n, wire, v in graph:
        node = w.parse(v) if n == w.GRAPH_NODE else None
        if (
            node is None
            or w.first(node, w.NODE_OP_TYPE) != b"MatMulIntegerToFloat"
            or bytes(w.first(node, w.NODE_DOMAIN, b"")) != b"com.microsoft"
        ):
            out.append((n, wire, v))
            continue
        inputs = w.strings(node, w.NODE_INPUT)
        if len(inputs) < 6 or not unsigned_weight(inputs[1]) or not zero_point_128(inputs[5]):
            out.append((n, wire, v))
            continue
        weight = inputs[1]
        if weight not in converted:
            s8 = f"{weight}.s8"
            while s8 in names:
                s8 += "_"
            names.add(s8)
            converted[weight] = s8
            new_nodes += [
                w.node("Cast", [weight], [f"{s8}.i32"], to=w.INT32),
                w.node("Sub", [f"{s8}.i32", offset], [f"{s8}.centred"]),
                w.node("Cast", [f"{s8}.centred"], [s8], to=w.INT8),
            ]
        # B becomes the int8 weight; its zero point is dropped (0), or left empty when a bias follows
        inputs = [*inputs[:1], converted[weight], *inputs[2:5], *([""] + inputs[6:] if len(inputs) > 6 else [])]
        rest = [f for f in node if f[0] != w.NODE_INPUT]
        out.append(w.message(w.GRAPH_NODE, [*(w.text(w.NODE_INPUT, i) for i in inputs), *rest]))
        changed += 1
    if not changed:
        return model, 0
    # the new nodes first (they read initializers only: a topological order still), then the graph as it was
    graph = [*new_nodes, *out, w.tensor(offset, np.array(ZERO_POINT, np.int32))]
    fields[at] = w.message(w.MODEL_GRAPH, graph)
    return w.encode(fields), changed
