"""The integer product form a quantized bundle runs in on this CPU: one stored form, the kernel form picked at load.

An int8-tokens bundle stores its weights once, as u8 with zero point 128 (export/per_token.py; every bundle exported so
far loads unchanged, and the CPUs without VNNI need no rewrite at all). At load the runtime picks, by the probe of
integer_kernels.py, the form this CPU computes exactly and fastest:

  unsigned  u8 x u8, weights as stored (zero point 128): exact everywhere MLAS runs.
  signed    u8 x s8, weights w - 128 as int8 (zero point 0): exact and faster where u8 x s8 runs on VNNI or AMX;
            inexact (saturated int16 pair sums) on AVX2 without VNNI, so it is never picked, nor forced, there.

The signed form is the stored graph rewritten in memory before its session is made: each MatMulIntegerToFloat's
weight W_u8 becomes Cast(Cast(W_u8, int32) - 128, int8), and its weight zero point is dropped (0). ONNX Runtime
folds those constant nodes into an int8 initializer while it optimizes the graph, before its kernels pack the
weights. The graph is edited with the onnx package, loaded without its external data: the weights stay in the
bundle's data file, and the session made from the edited bytes reads them there (policy.py). Every value is integer
and in range, so the products, and so the actions, are bit-identical to the unsigned form's where both are exact.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass

import numpy as np

from kinrt_edge.core.errors import BundleError, ConfigError
from kinrt_edge.runtime import integer_kernels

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


def signed_weights(source: bytes | str | os.PathLike) -> tuple[bytes | None, int]:
    """An ONNX model (its bytes, or its file: the external data is neither read nor needed) with each u8 x u8
    MatMulIntegerToFloat (weights u8 with zero point 128) made u8 x s8 (see the module doc): (the new model serialized,
    how many products changed); (None, 0) for a graph without such products."""
    import onnx  # only int8-tokens bundles on a CPU that picks the signed form get here: the rest never import it
    from google.protobuf.message import DecodeError
    from onnx import TensorProto, helper, numpy_helper
    from onnx.external_data_helper import uses_external_data

    try:
        model = onnx.load(io.BytesIO(source) if isinstance(source, bytes) else source, load_external_data=False)
    except DecodeError as err:
        raise BundleError(f"not an ONNX model ({err})") from None
    graph = model.graph
    tensors = {t.name: t for t in graph.initializer}
    names = {*tensors, *(o for node in graph.node for o in node.output)}

    def unique(name: str) -> str:
        while name in names:
            name += "_"
        names.add(name)
        return name

    def zero_point_128(name: str) -> bool:
        t = tensors.get(name)  # an inline u8 zero point (int8-tokens' is a scalar); external ones are left alone
        if t is None or t.data_type != TensorProto.UINT8 or uses_external_data(t):
            return False
        values = numpy_helper.to_array(t)
        return values.size > 0 and bool((values == ZERO_POINT).all())

    offset = unique("kernel_forms.zero_point_i32")
    converted: dict[str, str] = {}  # u8 weight -> its int8 value's name
    new_nodes, changed = [], 0
    for node in graph.node:
        if node.op_type != "MatMulIntegerToFloat" or node.domain != "com.microsoft":
            continue
        inputs = list(node.input)
        if (
            len(inputs) < 6
            or inputs[1] not in tensors
            or tensors[inputs[1]].data_type != TensorProto.UINT8
            or not zero_point_128(inputs[5])
        ):
            continue
        weight = inputs[1]
        if weight not in converted:
            s8 = converted[weight] = unique(f"{weight}.s8")
            new_nodes += [
                helper.make_node("Cast", [weight], [f"{s8}.i32"], to=TensorProto.INT32),
                helper.make_node("Sub", [f"{s8}.i32", offset], [f"{s8}.centred"]),
                helper.make_node("Cast", [f"{s8}.centred"], [s8], to=TensorProto.INT8),
            ]
        # B becomes the int8 weight; its zero point is dropped (0), or left empty when a bias follows
        inputs = [*inputs[:1], converted[weight], *inputs[2:5], *([""] + inputs[6:] if len(inputs) > 6 else [])]
        del node.input[:]
        node.input.extend(inputs)
        changed += 1
    if not changed:
        return None, 0
    # the new nodes first (they read initializers only: a topological order still), then the graph as it was
    nodes = [*new_nodes, *graph.node]
    del graph.node[:]
    graph.node.extend(nodes)
    graph.initializer.append(numpy_helper.from_array(np.array(ZERO_POINT, np.int32), offset))
    return model.SerializeToString(), changed
