"""Activation smoothing before int8 (SmoothQuant, Xiao et al. 2023): move the activations' outlier channels into the weights.

Per-tensor int8 activations (ORT's dynamic quantizer) waste their 256 levels when a few input channels of a matrix
product are much larger than the rest. For Y = X W with X produced by a normalization with a constant scale, any
s > 0 per input channel gives the same Y with X' = X / s (folded into the norm's scale, and its bias or a constant
shift added after it) and W' = diag(s) W. With s_j = max|X_j|^a / max|W_j|^(1 - a) both sides get flatter, so
per-tensor scales fit them better (a = 0.5 as the paper's default). The fp32 graph is exact up to rounding; only
its int8 version changes. ORT's own SmoothQuant runs through neural-compressor 2.x (numpy < 2) and static QDQ
only, which measured worse than dynamic int8 on our models (BENCHMARKS.md), hence this pass.

What it folds into: LayerNormalization, SimplifiedLayerNormalization and SkipSimplifiedLayerNormalization (output 0)
with initializer scales, optionally followed by an Add of a constant (adaRMS's shift), whose output only weight
MatMuls read. A weight read by several such producers (one per Euler step in an expert graph) takes one s for all.
"""

from __future__ import annotations

import tempfile
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
from onnx import numpy_helper

NORMS = {"LayerNormalization": (1, 2), "SimplifiedLayerNormalization": (1, None), "SkipSimplifiedLayerNormalization": (2, 3)}
ALPHA = 0.5
MIN_SCALE = 1e-5  # s below this would blow up the folded norm scale; a channel that small is left alone


@dataclass
class Producer:
    """A norm (and the constant shift after it) whose output, X, can be divided by s per channel."""

    constants: list[str]  # initializers that scale with X: the norm's scale and bias, the shift
    output: str  # X: what the weight MatMuls read


@dataclass
class Group:
    """Producers and the weights they feed, which must share one s."""

    producers: list[Producer] = field(default_factory=list)
    weights: set[str] = field(default_factory=set)


def smoothable_groups(model: onnx.ModelProto) -> list[Group]:
    """Every set of producers and weights that one s can smooth (see module doc)."""
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    readers = defaultdict(list)
    for node in g.node:
        for name in node.input:
            readers[name].append(node)
    outputs = {o.name for o in g.output}

    def weight_matmuls_only(name: str) -> list[str] | None:
        nodes = readers[name]
        if name in outputs or not nodes:
            return None
        if all(n.op_type == "MatMul" and n.input[0] == name and n.input[1] in inits for n in nodes):
            return [n.input[1] for n in nodes]
        return None

    producers: list[tuple[Producer, list[str]]] = []
    for node in g.node:
        if node.op_type not in NORMS:
            continue
        scale_at, bias_at = NORMS[node.op_type]
        constants = [node.input[scale_at]]
        if bias_at is not None and len(node.input) > bias_at and node.input[bias_at]:
            constants.append(node.input[bias_at])
        if not all(c in inits for c in constants):
            continue
        out = node.output[0]
        weights = weight_matmuls_only(out)
        if weights is None and len(readers[out]) == 1 and readers[out][0].op_type == "Add":  # adaRMS: norm * gain + shift
            add = readers[out][0]
            shift = add.input[1] if add.input[0] == out else add.input[0]
            if shift in inits and out not in outputs:
                constants.append(shift)
                out = add.output[0]
                weights = weight_matmuls_only(out)
        if weights is not None:
            producers.append((Producer(constants, out), weights))
    # union-find over weights: producers that share a weight share s
    parent: dict[str, str] = {}

    def root(w: str) -> str:
        while parent.setdefault(w, w) != w:
            w = parent[w]
        return w

    for _, weights in producers:
        for w in weights[1:]:
            parent[root(w)] = root(weights[0])
    groups: dict[str, Group] = defaultdict(Group)
    for producer, weights in producers:
        group = groups[root(weights[0])]
        group.producers.append(producer)
        group.weights.update(weights)
    # a weight also read by a MatMul outside the group would see unsmoothed inputs: drop such groups
    readers_of = defaultdict(set)
    for node in g.node:
        if node.op_type == "MatMul" and node.input[1] in inits:
            readers_of[node.input[1]].add(node.input[0])
    kept = []
    for group in groups.values():
        inputs = {p.output for p in group.producers}
        if all(readers_of[w] <= inputs for w in group.weights):
            kept.append(group)
    return kept


def activation_absmax(model: onnx.ModelProto, names: list[str], feeds: list[dict]) -> dict[str, np.ndarray]:
    """max |x| per last-axis channel of each named tensor over every feed, by running the graph in ORT."""
    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    known = {o.name for o in probe.graph.output}
    for name in names:
        if name not in known:
            probe.graph.output.append(onnx.helper.make_empty_tensor_value_info(name))
    options = onnxruntime.SessionOptions()
    options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_DISABLE_ALL  # keep every tensor by name
    with tempfile.TemporaryDirectory() as tmp:  # by file: a paper-width prefix is over protobuf's 2 GB
        path = Path(tmp) / "probe.onnx"
        onnx.save(probe, str(path), save_as_external_data=True, location="probe.data")
        session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        inputs = {i.name for i in session.get_inputs()}
        absmax: dict[str, np.ndarray] = {}
        for feed in feeds:
            values = session.run(names, {k: v for k, v in feed.items() if k in inputs})
            for name, value in zip(names, values):
                channel = np.abs(value.reshape(-1, value.shape[-1])).max(axis=0)
                absmax[name] = channel if name not in absmax else np.maximum(absmax[name], channel)
    return absmax


def smooth(model: onnx.ModelProto, feeds: list[dict], alpha: float = ALPHA) -> tuple[onnx.ModelProto, int]:
    """The model with every smoothable group's outliers moved into its weights (in place) -> (model, groups smoothed).
    ``feeds``: calibration inputs (recorded frames, not the ones the variant is judged on)."""
    groups = smoothable_groups(model)
    if not groups:
        return model, 0
    absmax = activation_absmax(model, sorted({p.output for grp in groups for p in grp.producers}), feeds)
    inits = {t.name: t for t in model.graph.initializer}
    arrays = {name: numpy_helper.to_array(inits[name]).astype(np.float32) for grp in groups for name in grp.weights}
    scaled_by: dict[str, int] = {}
    for index, group in enumerate(groups):
        x_max = np.max([absmax[p.output] for p in group.producers], axis=0)
        w_max = np.max([np.abs(arrays[w]).max(axis=1) for w in group.weights], axis=0)  # per input row
        s = np.power(np.maximum(x_max, 1e-8), alpha) / np.power(np.maximum(w_max, 1e-8), 1 - alpha)
        s = np.where(np.isfinite(s) & (s > MIN_SCALE), s, 1.0).astype(np.float32)
        for w in group.weights:
            arrays[w] = arrays[w] * s[:, None]
        for producer in group.producers:
            for c in producer.constants:
                if c in scaled_by:  # shared within the group: already divided; across groups: two different s
                    if scaled_by[c] != index:
                        raise ValueError(f"cannot smooth: {c} scales the outputs of normalizations in two groups")
                    continue
                scaled_by[c] = index
                value = numpy_helper.to_array(inits[c])
                inits[c].CopyFrom(numpy_helper.from_array((value / s).astype(value.dtype), c))
    for name, value in arrays.items():
        dtype = numpy_helper.to_array(inits[name]).dtype
        inits[name].CopyFrom(numpy_helper.from_array(value.astype(dtype), name))
    return model, len(groups)
