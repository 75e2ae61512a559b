"""`kinrt-edge add-inpainting BUNDLE`: real-time chunking for a bundle exported before it, without its checkpoint.

A bundle exported before real-time chunking has expert graphs of four inputs (noise, prefix K/V and mask): its
Euler loop cannot be told which actions the robot has already committed to. Its graphs are that loop unrolled,

    x_0 = Unsqueeze(noise);  x_{i+1} = Add(x_i, dt * v_i(x_i))  (i = 0..T-1);  actions = x_T[0]

so the inpainting a fresh export traces (export.graphs.ExpertGraph: RTC's guidance-free baseline) goes where it
sits there: before step i, the committed rows of x_i are replaced by the committed actions noised to the step's
time, t_i noise + (1 - t_i) action_prefix with t_i = 1 - i / T, and at the end by the actions themselves. The
graphs gain the inputs every bundle exported since takes (``action_prefix`` (H, D) normalized, ``delay`` ()), and
nothing else changes: their weights stay in the same data files byte for byte, and at d = 0 they compute what they
computed before, checked on seeded observations for every expert, with the committed rows at the largest delay.
The manifest then says ``rtc: {"method": "inpainting", "max_delay": H - 1}``, as an export of a model trained
without prefix conditioning does (the prefix graph's contract seal follows); a merged expert graph is rebuilt.
The bundle is rebuilt beside itself and swapped in when everything passed.
"""

from __future__ import annotations

import os
import shutil
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

from export import bundle_writer
from export.merged_experts import MERGED_FILE, add_merged_experts
from kinrt_edge.bench.observations import observation
from kinrt_edge.core.errors import ExportError
from kinrt_edge.core.graph_io import CACHE_INPUTS, EXPERT_OUTPUTS, LEGACY_EXPERT_INPUTS, PREFIX_OUTPUTS, expected_io, expert_feed
from kinrt_edge.core.manifest import CONTRACT_KEY, Manifest, write_manifest
from kinrt_edge.runtime.bundle import load_bundle
from kinrt_edge.runtime.policy import session_options

SAMPLES = 4
TOLERANCE = 1e-6  # at d = 0 every Where passes x_i through: the same kernels on the same values
NOT_OURS = "its expert graphs are not the unrolled Euler loop kinrt-edge exports ({}); re-export it from its checkpoint instead"


def euler_chain(graph: onnx.GraphProto, steps: int) -> list[str]:
    """[x_0, ..., x_T]: the tensors the unrolled Euler loop carries, x_0 the noise made (1, H, D), x_T what the
    ``actions`` output is read from. ExportError when the graph is not of that form."""
    readers = defaultdict(list)
    for node in graph.node:
        for name in node.input:
            readers[name].append(node)
    first = readers["noise"]
    if len(first) != 1 or first[0].op_type != "Unsqueeze":
        raise ExportError(NOT_OURS.format("the noise is not read once, by an Unsqueeze"))
    chain = [first[0].output[0]]
    for i in range(steps):
        x = chain[-1]
        step = [n for n in readers[x] if n.op_type == "Add" and x in n.input and len(set(n.input)) == 2]
        if len(step) != 1:
            raise ExportError(NOT_OURS.format(f"step {i} of {steps}: {len(step)} Adds continue x_{i}"))
        chain.append(step[0].output[0])
    last = readers[chain[-1]]
    if len(last) != 1 or list(last[0].output) != list(EXPERT_OUTPUTS):
        raise ExportError(NOT_OURS.format(f"after {steps} steps, x_{steps} is not what the actions are read from"))
    return chain


def inpainting_graph(model: onnx.ModelProto, steps: int, horizon: int) -> onnx.ModelProto:
    """An expert graph exported before real-time chunking -> the same graph with ``action_prefix`` and ``delay``
    inputs and the committed actions inpainted at every Euler step (see the module doc). Weights are untouched
    (loaded or not: external ones keep their file references)."""
    graph = model.graph
    if [i.name for i in graph.input] != list(LEGACY_EXPERT_INPUTS):
        raise ExportError(NOT_OURS.format(f"inputs {[i.name for i in graph.input]}, not {list(LEGACY_EXPERT_INPUTS)}"))
    chain = euler_chain(graph, steps)
    producer = {o: n for n in graph.node for o in n.output}
    axes = producer[chain[0]].input[1]  # the noise's Unsqueeze axes: reused for the committed actions

    def const(name: str, value: np.ndarray) -> str:
        graph.initializer.append(numpy_helper.from_array(value, f"rtc/{name}"))
        return f"rtc/{name}"

    positions = const("positions", np.arange(horizon, dtype=np.int64)[:, None])  # (H, 1): rows against the delay
    fixed, after = {}, defaultdict(list)  # x_i -> its inpainted version; the nodes that make it, by what they follow
    after[chain[0]] = [  # right after the noise's Unsqueeze: whatever makes its axes comes before it
        helper.make_node("Unsqueeze", ["action_prefix", axes], ["rtc/prefix"], name="rtc/prefix"),
        helper.make_node("Less", [positions, "delay"], ["rtc/committed"], name="rtc/committed"),  # (H, 1) bool
    ]
    for i, x in enumerate(chain):
        out = f"rtc/x{i}"
        if i < steps:
            t = 1.0 - i / steps
            noised, kept = f"rtc/noise_t{i}", f"rtc/prefix_t{i}"
            after[x] += [
                helper.make_node("Mul", [chain[0], const(f"t{i}", np.float32(t))], [noised], name=noised),
                helper.make_node("Mul", ["rtc/prefix", const(f"one_minus_t{i}", np.float32(1.0 - t))], [kept], name=kept),
                helper.make_node("Add", [noised, kept], [f"rtc/known{i}"], name=f"rtc/known{i}"),
                helper.make_node("Where", ["rtc/committed", f"rtc/known{i}", x], [out], name=out),
            ]
        else:  # t = 0: the committed actions as they are
            after[x].append(helper.make_node("Where", ["rtc/committed", "rtc/prefix", x], [out], name=out))
        fixed[x] = out
    for node in graph.node:  # every reader of x_i reads its inpainted version (the new nodes are not in graph.node yet)
        node.input[:] = [fixed.get(name, name) for name in node.input]
    nodes = []
    for node in graph.node:
        nodes.append(node)
        for out in node.output:
            nodes += after.get(out, [])
    del graph.node[:]
    graph.node.extend(nodes)
    committed_input = onnx.ValueInfoProto()
    committed_input.CopyFrom(graph.input[0])  # (H, D) float, as the noise
    committed_input.name = "action_prefix"
    graph.input.extend([committed_input, helper.make_tensor_value_info("delay", TensorProto.INT64, [])])
    return model


def _check(before: Manifest, after: Manifest, samples: int) -> dict:
    """Every expert, new graph against old on ``samples`` seeded observations: the largest difference at d = 0 and
    that of the committed rows from the actions committed at the largest delay (both must be ~0)."""
    opts = session_options(1)
    session = lambda m, spec: ort.InferenceSession(str(m.path(spec.file)), opts, providers=["CPUExecutionProvider"])  # noqa: E731
    prefix, transform, d = session(before, before.prefix), before.transform(), after.rtc["max_delay"]
    caches = []
    for i in range(samples):
        o = observation(i, before.camera_names, transform.state_stats, base_seed=7)
        out = dict(zip(PREFIX_OUTPUTS, prefix.run(list(PREFIX_OUTPUTS), transform.prefix_inputs(o.images, o.prompt, o.state))))
        rng = np.random.default_rng(i)
        noise = rng.standard_normal((before.horizon, before.action_dim)).astype(np.float32)
        committed = rng.uniform(-1, 1, noise.shape).astype(np.float32)
        caches.append((noise, [out[n] for n in CACHE_INPUTS], committed))
    at_zero, committed_rows = [], []
    for old_spec, new_spec in zip(before.experts, after.experts):
        old, new = session(before, old_spec), session(after, new_spec)
        worst_zero = worst_rows = 0.0
        for noise, cache, committed in caches:
            legacy = {k: v for k, v in expert_feed(noise, *cache).items() if k in LEGACY_EXPERT_INPUTS}
            want = old.run(list(EXPERT_OUTPUTS), legacy)[0]
            got = new.run(list(EXPERT_OUTPUTS), expert_feed(noise, *cache, committed, 0))[0]
            worst_zero = max(worst_zero, float(np.abs(got - want).max()))
            late = new.run(list(EXPERT_OUTPUTS), expert_feed(noise, *cache, committed, d))[0]
            worst_rows = max(worst_rows, float(np.abs(late[:d] - committed[:d]).max()))
        at_zero.append(worst_zero)
        committed_rows.append(worst_rows)
    return {"d0_max_abs_diff": at_zero, "committed_rows_max_abs_diff": committed_rows, "max_delay": d, "samples": samples}


def add_inpainting(bundle: Path, samples: int = SAMPLES, tolerance: float = TOLERANCE) -> Manifest:
    """Give a bundle exported before real-time chunking in-graph inpainting, in place (see the module doc)."""
    source = load_bundle(bundle)  # verified: what is rewritten is what the manifest hashed
    if source.rtc is not None:
        raise ExportError(f"{bundle}: its expert graphs already take the committed actions (rtc: {source.rtc['method']}); nothing to add")
    if source.quantization is not None:
        raise ExportError(
            f"{bundle} is quantized ({source.quantization}); add inpainting to the fp32 bundle it came from, then quantize that"
        )
    after_io = expected_io(source.config, rtc=True)["expert inputs"]
    rtc = {"method": "inpainting", "max_delay": source.horizon - 1}
    rewritten = {spec.file for spec in source.experts} | {source.prefix.file, MERGED_FILE}
    with bundle_writer.staged_bundle(bundle) as tmp:
        for name in source.files:
            if name not in rewritten:  # the weights: linked, not copied (the rewritten graphs get new files)
                try:
                    os.link(source.path(name), tmp / name)
                except OSError:  # a file system without hard links
                    shutil.copyfile(source.path(name), tmp / name)
        for spec in source.experts:
            model = onnx.load(str(source.path(spec.file)), load_external_data=False)
            onnx.save(inpainting_graph(model, source.steps, source.horizon), str(tmp / spec.file))
        target = replace(source, experts=tuple(replace(s, inputs=after_io) for s in source.experts), rtc=rtc, merged_experts=None, root=tmp)
        prefix = onnx.load(str(source.path(source.prefix.file)), load_external_data=False)
        seal = {p.key: p for p in prefix.metadata_props}
        if CONTRACT_KEY in seal:  # the contract now includes rtc: the seal follows
            seal[CONTRACT_KEY].value = target.contract_digest()
        onnx.save(prefix, str(tmp / source.prefix.file))
        record = _check(source, target, samples)
        worst = max(*record["d0_max_abs_diff"], *record["committed_rows_max_abs_diff"])
        if not worst <= tolerance:  # `not <=`: NaN fails
            raise ExportError(
                f"internal: the inpainting graphs differ from the bundle's by {worst:.3g} (tolerance {tolerance:g}); the bundle is left as it was"
            )
        target = replace(target, parity={**source.parity, "inpainting_added": {**record, "tolerance": tolerance}})
        if source.merged_experts is not None:
            target = add_merged_experts(tmp, target)
        written = write_manifest(tmp, target)
    return replace(written, root=Path(bundle))
