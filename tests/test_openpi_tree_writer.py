"""Random openpi / KinRT trees written with Orbax (export/openpi_tree_writer.py) import to the config they were written
for, leaf for leaf: the same writer makes the full-size checkpoint whose export BENCHMARKS.md measures."""

from __future__ import annotations

import dataclasses

import ml_dtypes
import numpy as np
import pytest

from export import checkpoint_sources, openpi_checkpoint
from export.openpi_tree_writer import dummy_size, full_size, leaf_shapes, write_tree


@pytest.mark.parametrize("experts", [4, 0])
def test_a_written_tree_imports_to_the_config_it_was_written_for(tmp_path, experts):
    config = dummy_size(experts)
    step = write_tree(tmp_path, config, seed=3)
    source = checkpoint_sources.detect(step)
    assert source.kind is checkpoint_sources.SourceKind.OPENPI_JAX
    model = checkpoint_sources.load_source(source).model
    wanted = dataclasses.asdict(config)
    got = dataclasses.asdict(model.cfg)
    if not experts:  # a dense tree says nothing of a router
        for key in ("top_k", "router_type", "router_hidden"):
            wanted.pop(key), got.pop(key)
    assert got == wanted


def test_bf16_leaves_widen_exactly_and_each_is_taken_once(tmp_path):
    step = write_tree(tmp_path, dummy_size(2), seed=4)
    params = openpi_checkpoint.read_params(step)
    assert {v.dtype for v in params.values()} == {np.dtype(ml_dtypes.bfloat16)}  # stored dtype, widened only when mapped
    q = params["PaliGemma/llm/layers/attn/q_einsum_1/w"].astype(np.float32)  # (depth, heads, width, hd)
    expert = params["PaliGemma/llm/layers/moe_1/expert_1/linear"].astype(np.float32)  # (depth, hidden, width)
    model = openpi_checkpoint.load_policy(params, openpi_checkpoint.infer_config(params), consume=True)
    assert params == {}  # consumed: every leaf dropped once mapped
    np.testing.assert_array_equal(model.expert_layers[2].attn.q.weight.detach().numpy(), q[2].transpose(0, 2, 1).reshape(-1, q.shape[2]))
    np.testing.assert_array_equal(model.expert_layers[3].ffn.experts[1].down.weight.detach().numpy(), expert[3].T)


def test_the_full_size_tree_is_kinrts():
    shapes = leaf_shapes(full_size())
    count = sum(int(np.prod(s)) for s in shapes.values())
    assert shapes["PaliGemma/llm/embedder/input_embedding"] == (257_152, 2048)
    assert shapes["PaliGemma/llm/global_router_1/context_proj/kernel"] == (2048, 1024)  # kinrt-code-facts.md section 2
    assert shapes["PaliGemma/img/Transformer/encoderblock/MlpBlock_0/Dense_0/kernel"] == (27, 1152, 4304)
    assert 4.2e9 < count < 4.3e9  # PaliGemma 2.9 B + expert 0.3 B + 4 experts' FFNs 0.9 B
