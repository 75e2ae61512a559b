"""The exporter's kernel fusions (export/fusions.py): the tiny checkpoint exported with them (the default) and with
`--no-fuse` computes the same actions, with and without committed actions; the fused graphs hold one fused op per
norm, rotary and attention of every Euler step, the expert graphs' attention on 3-D tensors (no head layout kernels);
ONNX Runtime runs fewer kernels for them."""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir
import onnxruntime as ort
import pytest

from export import fusions
from kinrt_edge.core.graph_io import CACHE_INPUTS, PREFIX_OUTPUTS, expert_feed
from kinrt_edge.runtime.bundle import load_bundle
from kinrt_edge.runtime.policy import Policy, session_options

TOLERANCE = 1e-4  # the exporter's fp32 parity tolerance


def op_counts(path: Path) -> collections.Counter:
    return collections.Counter(n.op_type for n in onnx.load(str(path), load_external_data=False).graph.node)


def kernel_count(path: Path, tmp: Path) -> int:
    """Nodes of the graph as ORT runs it (all optimizations on, as the runtime loads it)."""
    saved = tmp / f"{path.parent.name}_{path.stem}.ort.onnx"
    opts = session_options(1)
    opts.optimized_model_filepath = str(saved)
    opts.add_session_config_entry("session.optimized_model_external_initializers_file_name", saved.stem + ".data")
    ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    return sum(op_counts(saved).values())


def test_fused_expert_graph_has_one_op_per_pattern_and_step(tiny_bundle, tiny_bundle_unfused):
    m = load_bundle(tiny_bundle, verify=False)
    depth, steps = m.config.depth, m.steps
    for k in range(m.num_experts):  # each expert's graph is fused after its own weights are in
        fused = op_counts(m.path(m.experts[k].file))
        assert fused["RotaryEmbedding"] == 2 * depth * steps  # queries and keys
        assert fused["Attention"] == depth * steps
        # 2 norms per layer and the final one, every step; all but each step's first follow a residual Add
        assert fused["SkipSimplifiedLayerNormalization"] == 2 * depth * steps
        assert fused["SimplifiedLayerNormalization"] == steps
        assert fused["Softmax"] == fused["Pow"] == fused["Reciprocal"] == 0  # nothing left unfused
        # heads stay in (B, S, heads x hd): the only Transposes flatten each layer's prefix K and V, once per graph
        assert fused["Transpose"] == 2 * depth
        attention = [n for n in onnx.load(str(m.path(m.experts[k].file)), load_external_data=False).graph.node if n.op_type == "Attention"]
        heads = {a.name: a.i for n in attention for a in n.attribute if a.name.endswith("num_heads")}
        assert heads == {"q_num_heads": m.config.num_heads, "kv_num_heads": m.config.num_kv_heads}
    plain = op_counts(load_bundle(tiny_bundle_unfused, verify=False).path("expert_0.onnx"))
    assert plain["Softmax"] == depth * steps and plain["RotaryEmbedding"] == plain["Attention"] == 0
    assert sum(fused.values()) < 0.6 * sum(plain.values())


def test_fused_prefix_graph(tiny_bundle, tiny_bundle_unfused):
    m = load_bundle(tiny_bundle, verify=False)
    fused, plain = op_counts(m.path(m.prefix.file)), op_counts(load_bundle(tiny_bundle_unfused, verify=False).path("prefix.onnx"))
    depth = m.config.depth  # the Gemma stream: 2 rotaries, 1 attention, 2 norms per layer and the final one
    assert fused["RotaryEmbedding"] == 2 * depth and fused["Attention"] == depth + m.config.vit_depth  # the ViT's too
    assert fused["SimplifiedLayerNormalization"] + fused["SkipSimplifiedLayerNormalization"] == 2 * depth + 1
    assert sum(fused.values()) < sum(plain.values())


def test_ort_runs_fewer_kernels(tiny_bundle, tiny_bundle_unfused, tmp_path):
    for graph in ("prefix.onnx", "expert_0.onnx"):
        assert kernel_count(tiny_bundle / graph, tmp_path) < kernel_count(tiny_bundle_unfused / graph, tmp_path), graph


@pytest.mark.parametrize("delay", [0, 7])
def test_fused_and_tiny_bundle_unfuseds_compute_the_same(tiny_bundle, tiny_bundle_unfused, delay):
    fused, plain = Policy.load(tiny_bundle, threads=1), Policy.load(tiny_bundle_unfused, threads=1)
    rng = np.random.default_rng(delay)
    m = fused.manifest
    images = {name: rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for name in m.camera_names}
    state = rng.uniform(-0.5, 0.5, len(m.joint_names)).astype(np.float32)
    feed = fused.prefix_inputs(images, "pick up the box", state)
    outs = [dict(zip(PREFIX_OUTPUTS, p.prefix.run(list(PREFIX_OUTPUTS), feed))) for p in (fused, plain)]
    for name in PREFIX_OUTPUTS:
        a, b = (np.asarray(o[name], np.float64) for o in outs)
        assert np.abs(a - b).max() <= TOLERANCE * max(1.0, np.abs(b).max()), name
    noise = rng.standard_normal((m.config.horizon, m.config.action_dim)).astype(np.float32)
    committed = rng.uniform(-1, 1, noise.shape).astype(np.float32)
    ex = expert_feed(noise, *(outs[1][n] for n in CACHE_INPUTS), committed, delay)
    for k in range(m.num_experts):
        a, b = (p.run_expert(k, ex) for p in (fused, plain))
        assert np.abs(a - b).max() <= TOLERANCE, k
        if delay:  # the committed actions come back as given, fused or not
            np.testing.assert_allclose(a[:delay], committed[:delay], atol=TOLERANCE)


def test_flattened_heads_compute_the_same_actions_with_fewer_kernels(tiny_bundle_unfused, tmp_path, monkeypatch):
    """One expert graph fused with and without export.head_layout: the same actions to 1e-5 (d = 0 and d = 7, both
    layouts in ORT), and fewer kernels as ORT runs it."""
    m = load_bundle(tiny_bundle_unfused, verify=False)
    source = m.path(m.experts[1].file)
    paths = {}
    for form in ("4d", "3d"):
        model = ir.load(source)
        if form == "4d":
            monkeypatch.setattr(fusions, "flatten_heads", lambda model: 0)
        counts = fusions.fuse(model)
        monkeypatch.undo()
        assert (counts["heads_flattened"] == m.config.depth * m.steps) == (form == "3d"), counts
        paths[form] = tmp_path / form / "expert.onnx"
        paths[form].parent.mkdir()
        ir.save(model, paths[form], external_data="expert.data")
    sessions = {f: ort.InferenceSession(str(p), session_options(1), providers=["CPUExecutionProvider"]) for f, p in paths.items()}
    policy = Policy.load(tiny_bundle_unfused, threads=1, experts=[1])
    rng = np.random.default_rng(3)
    images = {name: rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for name in m.camera_names}
    state = rng.uniform(-0.5, 0.5, len(m.joint_names)).astype(np.float32)
    out = dict(zip(PREFIX_OUTPUTS, policy.prefix.run(list(PREFIX_OUTPUTS), policy.prefix_inputs(images, "pick up the box", state))))
    noise = rng.standard_normal((m.config.horizon, m.config.action_dim)).astype(np.float32)
    committed = rng.uniform(-1, 1, noise.shape).astype(np.float32)
    for delay in (0, 7):
        feed = expert_feed(noise, *(out[n] for n in CACHE_INPUTS), committed, delay)
        a, b = (sessions[f].run(None, feed)[0] for f in ("4d", "3d"))
        assert np.abs(a - b).max() <= 1e-5, delay
        assert np.abs(b - policy.run_expert(1, feed)).max() <= TOLERANCE, delay  # and the traced graph's actions
    assert kernel_count(paths["3d"], tmp_path) < kernel_count(paths["4d"], tmp_path)


@pytest.mark.parametrize(
    "overrides",
    [{"rtc_max_delay": 5}, {"architecture": "pi0", "state_mode": "linear", "norm_mode": "zscore", "num_experts": 0}],
    ids=["prefix-conditioned", "pi0"],
)
def test_other_expert_forms_export_with_flattened_heads(overrides, tmp_path):
    """A prefix-conditioned model (per-token time constants) and a dense pi0 expert: the export's parity against torch passes
    on graphs whose attention is in 3-D layout, every step's."""
    from export.checkpoint import random_checkpoint
    from export.exporter import export_bundle

    ckpt = random_checkpoint("tiny", seed=4, **overrides)
    m = export_bundle(ckpt, tmp_path / "bundle", steps=3, merged=False)
    attention = [n for n in onnx.load(str(m.path(m.experts[0].file)), load_external_data=False).graph.node if n.op_type == "Attention"]
    assert len(attention) == m.config.depth * m.steps
    assert all({a.name for a in n.attribute} >= {"q_num_heads", "kv_num_heads"} for n in attention)
    assert m.parity["end_to_end_max_abs_err"] <= TOLERANCE
