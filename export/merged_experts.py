"""`experts.onnx`: every expert's denoising in one graph, picked by an ``expert`` input, the shared weights held once.

The expert graphs differ only in each expert's own FFN weights (``expert_<k>.data``); attention, norms, the shared
FFN half and the time constants are the same tensors (``experts_shared.data``). One ORT session per expert graph
folds and prepacks its own copy of those shared tensors, so N sessions cost ~N times their memory; the merged
graph is one session that keeps them once (BENCHMARKS.md: peak RSS of all experts against one).

Its form (the "loop" form of ``studies/optimizations/merged_experts_study.py``, which measures the others): a flat chain
r_k = If(expert == k, expert k's whole T-step body, r_{k-1}), every branch one graph deep (ORT 1.32 prepacks only a
nested chain's first branch), and every subexpression of the weights alone hoisted to the main graph so ORT folds
it once, the shared ones once for all experts. The graph reads the bundle's data files where they are: it adds a
small `.onnx` file and no weights.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import helper

from export import bundle_writer
from kinrt_edge.core.errors import ExportError
from kinrt_edge.core.graph_io import EXPERT_INDEX_INPUT, EXPERT_OUTPUTS, GraphSpec, merged_expert_inputs
from kinrt_edge.core.manifest import Manifest, write_manifest
from kinrt_edge.runtime.bundle import load_bundle

MERGED_FILE = "experts.onnx"
PARITY_TOLERANCE = 1e-5  # the same graph run in another session: only the kernels' summation order may differ


def own_names(models: list[onnx.ModelProto]) -> set[str]:
    """Initializers that are not the same entry in every expert graph (for external ones: file, offset, length)."""
    first = {t.name: t.SerializeToString() for t in models[0].graph.initializer}
    own = set()
    for m in models[1:]:
        own |= {t.name for t in m.graph.initializer if first.get(t.name) != t.SerializeToString()}
    return own


def constant_nodes(graph: onnx.GraphProto, own: set[str]) -> tuple[list, set[str], set[str]]:
    """(nodes computed from initializers only, in graph order; their outputs; the subset of outputs that depend on
    an expert's own weights). These are what ORT constant-folds: hoisted out of branches, ORT folds them once."""
    const = {t.name for t in graph.initializer}
    dependent = set(own)
    nodes = []
    for node in graph.node:
        if node.input and all(i == "" or i in const for i in node.input):
            nodes.append(node)
            const.update(node.output)
            if any(i in dependent for i in node.input):
                dependent.update(node.output)
    return nodes, const, dependent


def renamed(node: onnx.NodeProto, rename) -> onnx.NodeProto:
    copy = onnx.NodeProto()
    copy.CopyFrom(node)
    copy.input[:] = [rename(i) if i else i for i in node.input]
    copy.output[:] = [rename(o) for o in node.output]
    if copy.name:  # node names unique within each graph: the first output's name is
        copy.name = f"{copy.output[0]}/node"
    return copy


def value_info(name: str, template: onnx.ValueInfoProto | None) -> onnx.ValueInfoProto:
    if template is None:  # the type is enough: ORT infers shapes through If
        return helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, None)
    info = onnx.ValueInfoProto()
    info.CopyFrom(template)
    info.name = name
    return info


def flat_chain(branches: list, outputs: list[str], types: dict, tag: str, fallback: list[str], first: int = 0) -> list:
    """r_k = If(expert == k, branch k, r_{k-1}) for k = first, first + 1, ...; r_{first-1} = ``fallback`` (outer-scope
    values of the outputs' types: a placeholder the chain replaces, or expert 0's own tensors). ``branches``: (nodes,
    output names) per expert. Every branch is one graph deep; the chain's last result is ``outputs``."""
    nodes, previous = [], fallback
    last = first + len(branches) - 1
    for k, (body, outs) in enumerate(branches, start=first):
        names = outputs if k == last else [f"{tag}/r{k}/{o}" for o in outputs]
        keep = [f"{tag}/keep{k}/{o}" for o in outputs]
        then = helper.make_graph(body, f"{tag}_e{k}", [], [value_info(o, types.get(r)) for o, r in zip(outs, outputs)])
        otherwise = helper.make_graph(
            [helper.make_node("Identity", [p], [q]) for p, q in zip(previous, keep)],
            f"{tag}_keep{k}",
            [],
            [value_info(q, types.get(r)) for q, r in zip(keep, outputs)],
        )
        nodes.append(helper.make_node("If", [f"{EXPERT_INDEX_INPUT}_is_{k}"], names, then_branch=then, else_branch=otherwise))
        previous = names
    return nodes


def expert_tests(count: int) -> list:
    """The booleans the chain branches on: ``expert_is_<k>`` = (expert == k)."""
    constant = lambda k: helper.make_tensor(f"{EXPERT_INDEX_INPUT}_{k}", onnx.TensorProto.INT64, [], [k])  # noqa: E731
    consts = [helper.make_node("Constant", [], [f"{EXPERT_INDEX_INPUT}_{k}"], value=constant(k)) for k in range(count)]
    tests = [
        helper.make_node("Equal", [EXPERT_INDEX_INPUT, f"{EXPERT_INDEX_INPUT}_{k}"], [f"{EXPERT_INDEX_INPUT}_is_{k}"]) for k in range(count)
    ]
    return consts + tests


def own_of(k: int, name: str) -> str:
    return f"expert{k}/{name}"


def merged_initializers(models: list[onnx.ModelProto], own: set[str]) -> list[onnx.TensorProto]:
    """The shared initializers once (expert 0's entries), then each expert's own under ``expert<k>/<name>``; external
    ones keep pointing where they lie."""
    inits = [t for t in models[0].graph.initializer if t.name not in own]
    for k, model in enumerate(models):
        for t in model.graph.initializer:
            if t.name in own:
                copy = onnx.TensorProto()
                copy.CopyFrom(t)
                copy.name = own_of(k, t.name)
                inits.append(copy)
    return inits


def merged_model(models: list[onnx.ModelProto], nodes: list, name: str, own: set[str]) -> onnx.ModelProto:
    """The graph of ``nodes`` with the expert graphs' inputs plus ``expert``, their outputs and initializers."""
    base = models[0].graph
    inputs = [*base.input, helper.make_tensor_value_info(EXPERT_INDEX_INPUT, onnx.TensorProto.INT64, [])]
    produced = {o for n in nodes for o in n.output}  # a value computed inside a branch has no main-graph value_info
    infos = [v for v in base.value_info if v.name in produced]
    graph = helper.make_graph(nodes, name, inputs, list(base.output), merged_initializers(models, own), value_info=infos)
    return helper.make_model(graph, opset_imports=list(models[0].opset_import), ir_version=models[0].ir_version)


def build_merged_graph(models: list[onnx.ModelProto]) -> onnx.ModelProto:
    """The expert graphs (loaded without their external data) -> the merged graph (see the module doc)."""
    if len(models) < 2:
        raise ExportError("a merged expert graph needs two experts or more (a dense model has one expert graph)")
    base, own = models[0].graph, own_names(models)
    const, _, dependent = constant_nodes(base, own)
    const_ids = {id(n) for n in const}
    body = [n for n in base.node if id(n) not in const_ids]
    in_expert = lambda k: lambda name: own_of(k, name) if name in dependent else name  # noqa: E731
    hoisted = [n for n in const if not any(o in dependent for o in n.output)]
    for k in range(len(models)):  # each expert's own weight-only subexpressions, under its names
        hoisted += [renamed(n, in_expert(k)) for n in const if any(o in dependent for o in n.output)]
    outputs = [o.name for o in base.output]
    local = {o for n in body for o in n.output}
    branches = []
    for k in range(len(models)):
        name = lambda v, k=k: f"b{k}/{v}" if v in local else in_expert(k)(v)  # noqa: E731
        branches.append(([renamed(n, name) for n in body], [name(o) for o in outputs]))
    types = {v.name: v for v in (*base.value_info, *base.output)}
    placeholder = [base.input[0].name] * len(outputs)  # noise: the shape of the actions, never returned
    nodes = [*hoisted, *expert_tests(len(models)), *flat_chain(branches, outputs, types, "loop", placeholder)]
    return merged_model(models, nodes, "experts", own)


def merged_spec(expert: GraphSpec) -> GraphSpec:
    """The manifest's record of the merged graph: an expert graph's inputs, then ``expert`` () int64."""
    return GraphSpec(MERGED_FILE, merged_expert_inputs(expert.inputs), expert.outputs)


def _random_feed(spec: GraphSpec, max_delay: int, rng: np.random.Generator) -> dict:
    """Inputs of the expert graphs' shapes; a committed prefix at the largest delay the graphs take (its path runs too)."""
    feed = {}
    for t in spec.inputs:
        if t.dtype == "bool":
            feed[t.name] = np.ones(t.shape, bool)
        elif t.dtype == "int64":
            feed[t.name] = np.asarray(max_delay, np.int64)
        else:
            feed[t.name] = rng.standard_normal(t.shape).astype(np.float32)
    return feed


def check_merged(root: Path, manifest: Manifest, threads: int = 1) -> float:
    """The merged graph at each expert index against that expert's own graph, on one random feed (d = 0 and the
    largest delay): the largest absolute difference; ExportError above PARITY_TOLERANCE."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.log_severity_level = threads, 3
    session = lambda file: ort.InferenceSession(str(root / file), opts, providers=["CPUExecutionProvider"])  # noqa: E731
    merged = session(MERGED_FILE)
    delays = sorted({0, manifest.rtc["max_delay"] if manifest.rtc else 0})
    worst = 0.0
    for k, spec in enumerate(manifest.experts):
        single = session(spec.file)
        for d in delays:
            feed = _random_feed(spec, d, np.random.default_rng(k))
            want = single.run(list(EXPERT_OUTPUTS), feed)[0]
            got = merged.run(list(EXPERT_OUTPUTS), {**feed, EXPERT_INDEX_INPUT: np.asarray(k, np.int64)})[0]
            worst = max(worst, float(np.abs(got - want).max()))
        del single
    if not worst <= PARITY_TOLERANCE:  # `not <=`: NaN fails
        raise ExportError(f"internal: the merged expert graph differs from the expert graphs by {worst:.3g} (limit {PARITY_TOLERANCE:g})")
    return worst


def add_merged_experts(root: Path, manifest: Manifest) -> Manifest:
    """Write `experts.onnx` into the bundle folder ``root`` (a staging folder: the manifest is written after) from its
    expert graphs, check it, and return the manifest that lists it (unchanged for a dense model: nothing to merge)."""
    if len(manifest.experts) < 2:
        return manifest
    models = [onnx.load(str(root / g.file), load_external_data=False) for g in manifest.experts]
    onnx.save(build_merged_graph(models), str(root / MERGED_FILE))
    worst = check_merged(root, manifest)
    parity = {**manifest.parity, "merged_experts_max_abs_diff": worst}
    return replace(manifest, merged_experts=merged_spec(manifest.experts[0]), parity=parity)


def merge_into_bundle(bundle: Path) -> Manifest:
    """`kinrt-edge merge-experts BUNDLE`: give a bundle exported without it (older, or --no-merged-experts) its merged
    graph. The bundle is rebuilt beside itself (its files hard-linked, not copied) and swapped in when complete."""
    source = load_bundle(bundle)  # verified: what is merged is what the manifest hashed
    if len(source.experts) < 2:
        raise ExportError(f"{bundle} has one expert graph (a dense model): there is nothing to merge")
    with bundle_writer.staged_bundle(bundle) as tmp:
        for name in source.files:
            if name != MERGED_FILE:  # rebuilt below
                try:
                    os.link(source.path(name), tmp / name)
                except OSError:  # a file system without hard links
                    shutil.copyfile(source.path(name), tmp / name)
        manifest = add_merged_experts(tmp, replace(source, merged_experts=None, root=tmp))
        written = write_manifest(tmp, manifest)
    return replace(written, root=Path(bundle))
