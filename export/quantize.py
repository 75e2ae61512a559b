"""`kinrt-edge export --quantize METHOD`: a lower-precision variant of a bundle, with ONNX Runtime's quantization tools.

Methods (QUANTIZATIONS):
  int8          dynamic: weights of every matrix product with a constant right-hand side int8 (per output channel,
                symmetric, 7-bit range), activations quantized per call and per tensor (uint8); no calibration data needed.
  int8-weights  weight-only, block-wise (ORT's MatMulNBits, 8 bits, blocks of 32 along the input, symmetric): one
                scale per 32 weights instead of one per channel; the experts compute in int8 with activations
                quantized per block of 32 inside the kernel (not per tensor), the prefix in fp32 (ACCURACY_LEVEL).
  int4          the same with 4-bit weights (half the weight bytes again, coarser).
  int8-tokens   the prefix graph's products in int8 with one activation scale per token (row) instead of per tensor,
                8-bit weights per output column, stored unsigned (u8 x u8, exact on AVX2; export/per_token.py); the
                runtime runs them as u8 x s8 where this CPU computes that exactly and faster (VNNI, AMX: picked at load,
                kinrt_edge/runtime/kernel_forms.py); the expert graphs stay fp32 (PER_TOKEN_GRAPHS).
Attention products (both sides computed) stay fp32, as do the action in/out projections and the router (keep_fp32).
The graphs keep their names and IO, so the runtime loads a variant like any bundle; the manifest names the method in
`quantization` and records the variant's fidelity against the fp32 bundle it came from, which must pass the gate
(max action error <= 2 % of the action range, router agreement >= 99 %) or nothing is written: on frames of a
held-out demonstration set when one is given (`--fidelity-data`), else on seeded synthetic observations.

ORT's quantizers only rewrite a MatMul whose weight is an initializer; the exported graphs
feed some MatMuls through a Transpose of a weight (nn.Linear layout) or through the
folded FFN's Concat(shared, expert). Both are rewritten first, exactly:
    MatMul(x, Transpose(W))           -> MatMul(x, W^T)             (one W^T, however many steps use it)
    MatMul(x, Concat(A, B, axis=-1))  -> Concat(MatMul(x, A), MatMul(x, B))
    MatMul(h, Concat(C, D, axis=0))   -> MatMul(h[..., :k], C) + MatMul(h[..., k:], D)
so the shared half stays its own tensor: byte-identical (and stored once) in every expert graph.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir
import onnxruntime
from onnx import helper, numpy_helper

from export import bundle_writer, tokenizer_file
from export.large_graphs import drop_unused_initializers, value_shapes
from export.merged_experts import add_merged_experts
from export.per_token import quantize_per_token
from kinrt_edge.bench import fidelity
from kinrt_edge.bench.dataset_observations import dataset_observations
from kinrt_edge.bench.observations import observation
from kinrt_edge.core.errors import ExportError
from kinrt_edge.core.manifest import QUANTIZATIONS, Manifest, write_manifest
from kinrt_edge.core.paligemma_tokenizer import PaliGemmaTokenizer
from kinrt_edge.runtime.bundle import load_bundle
from kinrt_edge.runtime.policy import Policy

QUANTIZED_OPS = ["MatMul"]
# What `export --quantize` holds every variant to (checked against the fp32 bundle).
MAX_ERR_PCT_RANGE = 2.0
MIN_ROUTER_AGREEMENT = 0.99
DATASET_SEED = 0  # which frames of a held-out set the gate draws
BLOCK_SIZE = 32  # weight-only methods: one scale per 32 input rows of each output column
WEIGHT_BITS = {"int8-weights": 8, "int4": 4}
# MatMulNBits' accuracy_level per graph: 4 computes in int8 (activations quantized per block, the fast CPU path),
# 1 in fp32 from the dequantized weights. On the shipped demo bundle int8 activations in the prefix flip the router
# and miss the fidelity gate, in the experts they do not (figures: BENCHMARKS.md and docs/notes/benchmarks-history.md).
ACCURACY_LEVEL = {"prefix": 1, "expert": 4}
# Where int8-tokens quantizes: the prefix (most of a paper-width chunk). Per-token int8 in the experts as well takes the
# shipped bundle's action error over the fidelity gate (docs/notes/benchmarks-history.md, "Per-token int8").
PER_TOKEN_GRAPHS = ("prefix",)
_COMPUTE = {1: "fp32", 2: "fp16", 3: "bf16", 4: "int8 with activations quantized per block"}  # MatMulNBits accuracy_level


def prepare_for_quantization(model: onnx.ModelProto) -> onnx.ModelProto:
    """Rewrite weight Transposes and weight Concats so every weight MatMul has an initializer B (see module doc)."""
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    producer = {out: node for node in g.node for out in node.output}
    transposed: dict[tuple, str] = {}
    nodes = []
    for node in g.node:
        if node.op_type == "MatMul":
            b = producer.get(node.input[1])
            if b is not None and b.op_type == "Transpose" and b.input[0] in inits:
                node.input[1] = _transposed(g, inits, transposed, b)
            elif b is not None and b.op_type == "Concat" and all(i in inits for i in b.input):
                nodes.extend(_split_concat_matmul(g, inits, node, b))
                continue
        nodes.append(node)
    del g.node[:]
    g.node.extend(nodes)
    _drop_dead(g)
    return model


def _transposed(g, inits, cache, node) -> str:
    perm = tuple(next((a.ints for a in node.attribute if a.name == "perm"), ()))
    key = (node.input[0], perm)
    if key not in cache:
        w = numpy_helper.to_array(inits[node.input[0]])
        name = f"{node.input[0]}.T"
        g.initializer.append(numpy_helper.from_array(np.ascontiguousarray(w.transpose(perm or None)), name))
        inits[name] = g.initializer[-1]
        cache[key] = name
    return cache[key]


def _split_concat_matmul(g, inits, matmul, concat) -> list:
    x, y = matmul.input[0], matmul.output[0]
    parts = list(concat.input)
    rank = len(inits[parts[0]].dims)
    axis = next(a.i for a in concat.attribute if a.name == "axis") % rank
    products = [f"{y}.part{i}" for i in range(len(parts))]
    if axis == rank - 1:  # columns: each part gives its own output columns
        return [
            *(helper.make_node("MatMul", [x, p], [out]) for p, out in zip(parts, products)),
            helper.make_node("Concat", products, [y], axis=-1),
        ]
    if axis == rank - 2:  # rows: each part takes its slice of x's last dimension; the products add up
        nodes, start = [], 0
        for i, (p, out) in enumerate(zip(parts, products)):
            k = inits[p].dims[-2]
            names = [f"{y}.slice{i}.{what}" for what in ("starts", "ends", "axes")]
            for name, value in zip(names, ([start], [start + k], [-1])):
                g.initializer.append(numpy_helper.from_array(np.array(value, np.int64), name))
            nodes += [helper.make_node("Slice", [x, *names], [f"{y}.x{i}"]), helper.make_node("MatMul", [f"{y}.x{i}", p], [out])]
            start += k
        total = products[0]
        for i, out in enumerate(products[1:], 1):
            nodes.append(helper.make_node("Add", [total, out], [y if i == len(products) - 1 else f"{y}.sum{i}"]))
            total = nodes[-1].output[0]
        return nodes
    raise ExportError(f"internal: cannot split {concat.name}: Concat on axis {axis} of a rank-{rank} weight")


def _drop_dead(g) -> None:
    """Remove nodes and initializers nothing reads any more (the old Transposes and Concats)."""
    outputs = {o.name for o in g.output}
    while True:
        used = {i for n in g.node for i in n.input} | outputs
        dead = [n for n in g.node if not any(o in used for o in n.output)]
        if not dead:
            break
        for n in dead:
            g.node.remove(n)
    drop_unused_initializers(g, {i for n in g.node for i in n.input} | outputs)


def keep_fp32(model: onnx.ModelProto, action_dim: int) -> list[str]:
    """Weight products left in fp32: MatMuls that read or write the action space (the D-wide in/out
    projections, where int8 error lands directly on the actions), those on a single row, and every Gemm (the
    router on the pooled prefix, whose argmax is the expert choice). Together well under 1 % of the FLOPs."""
    shapes = value_shapes(model)
    weights = {t.name: list(t.dims) for t in model.graph.initializer}
    keep = []
    for node in model.graph.node:
        if node.op_type == "MatMul" and node.input[1] in weights:
            rows = int(np.prod(shapes.get(node.input[0], [0, 0])[:-1]))
            if action_dim in weights[node.input[1]] or rows == 1:
                keep.append(node.name)
        elif node.op_type == "Gemm":  # the router's layers: ORT's dynamic quantizer makes each Gemm a MatMul named so
            keep += [node.name, f"{node.name}_MatMul"]
    return keep


def quantize_graph(src: Path, dst: Path, action_dim: int, method: str = "int8", graph: str = "expert") -> ir.Model:
    """One graph ("prefix" or "expert") -> its quantized version by ``method`` (written to dst with its own external
    data, returned as IR)."""
    model = prepare_for_quantization(onnx.load(str(src)))
    for i, node in enumerate(model.graph.node):  # the quantizers address nodes by name
        node.name = node.name or f"node_{i}"
    excluded = keep_fp32(model, action_dim)
    logging.getLogger().setLevel(logging.ERROR)  # the quantizer's "consider pre-processing" advice: done above
    if method in WEIGHT_BITS:
        _weight_only(model, dst, WEIGHT_BITS[method], ACCURACY_LEVEL[graph], excluded)
    elif method == "int8-tokens":
        if graph in PER_TOKEN_GRAPHS:
            quantize_per_token(model, excluded)
        onnx.save(model, str(dst), save_as_external_data=True, location=dst.name + ".data")
    else:
        _dynamic(model, dst, excluded)
    quantized = ir.load(dst)
    source_meta = {p.key: p.value for p in onnx.load(str(src), load_external_data=False).metadata_props}
    quantized.metadata_props.update(source_meta)  # the export's contract seal travels with the graph
    return quantized


def _dynamic(model: onnx.ModelProto, dst: Path, excluded: list[str], reduce_range: bool = True) -> None:
    # Imported here: it costs ~14 MiB of RSS, and the latency studies import this module only to
    # prepare graphs (their memory figures in BENCHMARKS.md are measured without it).
    from onnxruntime.quantization import QuantType, quantize_dynamic

    prepared = dst.with_name(dst.stem + ".prepared.onnx")
    onnx.save(model, str(prepared), save_as_external_data=True, location=prepared.name + ".data")
    quantize_dynamic(
        prepared,
        dst,
        op_types_to_quantize=QUANTIZED_OPS,
        per_channel=True,
        # 7-bit weights: x86 CPUs without VNNI multiply u8 x s8 pairs into saturating int16 sums, which full-range
        # weights overflow (docs/notes/benchmarks-history.md)
        reduce_range=reduce_range,
        weight_type=QuantType.QInt8,
        nodes_to_exclude=excluded,
        use_external_data_format=True,
        extra_options={"MatMulConstBOnly": True},
    )


def _weight_only(model: onnx.ModelProto, dst: Path, bits: int, accuracy_level: int, excluded: list[str]) -> None:
    from onnxruntime.quantization.matmul_nbits_quantizer import MatMulNBitsQuantizer

    quantizer = MatMulNBitsQuantizer(
        model,
        bits=bits,
        block_size=BLOCK_SIZE,
        is_symmetric=True,
        accuracy_level=accuracy_level,
        nodes_to_exclude=excluded,
        op_types_to_quantize=tuple(QUANTIZED_OPS),
    )
    quantizer.process()
    quantizer.model.save_model_to_file(str(dst), use_external_data_format=True)


def _details(method: str) -> dict:
    if method in WEIGHT_BITS:
        return {
            "tool": f"onnxruntime.quantization.matmul_nbits_quantizer.MatMulNBitsQuantizer (onnxruntime {onnxruntime.__version__})",
            "weights": f"int{WEIGHT_BITS[method]}, symmetric, blocks of {BLOCK_SIZE} input rows per output column (MatMulNBits)",
            "activations": "fp32 in and out; inside the kernel "
            + ", ".join(f"the {graph} computes in {_COMPUTE[level]} (accuracy_level {level})" for graph, level in ACCURACY_LEVEL.items()),
            "accuracy_level": dict(ACCURACY_LEVEL),
        }
    if method == "int8-tokens":
        return {
            "tool": "export/per_token.py (com.microsoft MatMulIntegerToFloat; the product form is picked at load: kinrt_edge/runtime/kernel_forms.py)",
            "weights": "int8 per output column, symmetric, full 8 bits (stored as uint8, zero point 128)",
            "activations": "int8 per token (row), symmetric, computed per call (stored as uint8, zero point 128)",
            "graphs": list(PER_TOKEN_GRAPHS),
        }
    return {
        "tool": f"onnxruntime.quantization.quantize_dynamic (onnxruntime {onnxruntime.__version__})",
        "weights": "int8 in 7 bits (reduce_range: no int16 saturation on CPUs without VNNI), symmetric, per output channel",
        "activations": "uint8, per tensor, computed per call (dynamic)",
    }


def quantize_bundle(
    src: str | Path,
    out_dir: str | Path,
    method: str = "int8",
    force: bool = False,
    fidelity_samples: int = 16,
    max_err_pct_range: float = MAX_ERR_PCT_RANGE,
    min_router_agreement: float = MIN_ROUTER_AGREEMENT,
    progress: Callable[[str], None] = lambda msg: None,
    fidelity_data: str | Path | None = None,
) -> Manifest:
    """An fp32 bundle -> its ``method`` variant in `out_dir`, checked against the fp32 bundle before it is moved into place.

    ``fidelity_data``: a held-out demonstration set; the gate is then taken on ``fidelity_samples`` of its frames
    (what the robot's cameras show; `bench.dataset_observations`), and the seeded synthetic observations' figures
    are recorded beside it. Without it the synthetic ones gate."""
    if method not in QUANTIZATIONS:
        raise ExportError(f"unknown quantization {method!r}; choose one of {', '.join(QUANTIZATIONS)}")
    out_dir = Path(out_dir)
    bundle_writer.check_target(out_dir, force)  # before verifying the source's sha256s: refusing is instant
    bundle_writer.remove_stale_staging(out_dir)
    source = load_bundle(src)
    if source.quantization:
        raise ExportError(f"{src} is already quantized ({source.quantization}); quantize the fp32 bundle it came from")
    # read before any work: a missing or small set is one clear error, not a failure after quantizing
    frames = None if fidelity_data is None else dataset_observations(fidelity_data, source, fidelity_samples, seed=DATASET_SEED)
    with bundle_writer.staged_bundle(out_dir) as tmp:
        with tempfile.TemporaryDirectory(dir=tmp.parent, prefix=f".{out_dir.name}.work-") as work:
            D = source.action_dim
            progress("quantizing the prefix graph")
            prefix_ir = quantize_graph(source.path(source.prefix.file), Path(work) / "prefix.onnx", D, method, "prefix")
            expert_irs = []
            for k, g in enumerate(source.experts):
                progress(f"quantizing expert graph {k}")
                expert_irs.append(quantize_graph(source.path(g.file), Path(work) / f"expert_{k}.onnx", D, method, "expert"))
            prefix_spec = bundle_writer.graph_spec(prefix_ir, "prefix.onnx")
            expert_specs = tuple(bundle_writer.graph_spec(m, f"expert_{k}.onnx") for k, m in enumerate(expert_irs))
            _check_same_io(source, prefix_spec, expert_specs)
            bundle_writer.write_graph(prefix_ir, tmp, "prefix")
            sharing = bundle_writer.write_expert_graphs(expert_irs.__getitem__, len(expert_irs), tmp)
            if isinstance(source.tokenizer, PaliGemmaTokenizer):  # the variant prompts with the same model file
                tokenizer_file.copy_into(source.tokenizer, source.path(source.tokenizer.file), tmp)
        details = {
            **_details(method),
            "ops": QUANTIZED_OPS,
            "kept_fp32": "attention products (no constant side), action in/out projections, the router",
            "source_files": {name: entry.sha256 for name, entry in source.files.items()},
        }
        manifest = replace(
            source,
            prefix=prefix_spec,
            experts=expert_specs,
            weight_sharing=sharing,
            quantization=method,
            quantization_details=details,
            parity={**source.parity, "of": "the fp32 graphs this variant was quantized from"},
            merged_experts=None,
        )
        if source.merged_experts is not None:  # the variant's own merged graph, of its quantized expert graphs
            manifest = add_merged_experts(tmp, manifest)
        write_manifest(tmp, manifest)
        # One policy in memory at a time: the fp32 chunks first, then the variant's (a full-size fp32 prefix session
        # alone is 11.3 GiB, so the two side by side do not fit a 24 GiB machine).
        progress(f"fp32 chunks on {fidelity_samples} seeded observations" + ("" if frames is None else f" and frames of {fidelity_data}"))
        fp32 = Policy.load(source.root)
        cameras, state_stats, action_stats = fp32.manifest.camera_names, fp32.state_stats, fp32.action_stats
        sets = {"synthetic": lambda i: observation(i, cameras, state_stats, base_seed=1)}
        if frames is not None:
            sets["frames"] = frames.__getitem__
        references = {name: fidelity.outputs_of(fp32, fidelity_samples, s) for name, s in sets.items()}
        del fp32
        progress(f"checking {method} against them")
        variant = Policy.load(tmp)
        found = {
            name: fidelity.compare(variant, fidelity.outputs_of(variant, fidelity_samples, s), references[name], s, action_stats)
            for name, s in sets.items()
        }
        del variant
        figures = {"reference": "fp32 bundle", "seed": 1, **found["synthetic"]}
        if frames is not None:
            figures = {
                "reference": "fp32 bundle",
                "observations": f"frames of {Path(fidelity_data).name}",
                "seed": DATASET_SEED,
                **found["frames"],
                "synthetic": figures,  # recorded, not gated: a trained router has no preference on smooth noise
            }
        where = "synthetic observations" if frames is None else f"frames of {fidelity_data}"
        # `not <=`: a NaN error fails the gate
        if not figures["max_abs_err_pct_range"] <= max_err_pct_range or figures["router_agreement"] < min_router_agreement:
            raise ExportError(
                f"{method} fidelity too low on {where}: max abs action error {figures['max_abs_err_pct_range']:.2f} % of the action "
                f"range (limit {max_err_pct_range:g} %), router agreement {figures['router_agreement']:.0%} (limit "
                f"{min_router_agreement:.0%}); serve the fp32 bundle"
            )
        manifest = write_manifest(tmp, replace(manifest, fidelity=figures))
    return replace(manifest, root=out_dir)


def _check_same_io(source: Manifest, prefix, experts) -> None:
    pairs = [("prefix", source.prefix, prefix), *((f"expert {k}", b, a) for k, (b, a) in enumerate(zip(source.experts, experts)))]
    for what, b, a in pairs:
        if (b.inputs, b.outputs) != (a.inputs, a.outputs):
            raise ExportError(f"internal: quantizing changed the {what} graph's inputs/outputs; the runtime contract would break")
