"""openpi's own JAX pi0.5 (run once as a reference oracle: tests/fixtures/openpi/pi05_dummy/README.md) against
the same Orbax checkpoint imported into export/model.py: the tree maps leaf for leaf and the math agrees.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from export.openpi_checkpoint import (
    OpenpiImportError,
    infer_config,
    is_openpi_checkpoint,
    load_policy,
    merge_lora,
    read_norm_stats,
    read_params,
)

FIXTURE = Path(__file__).parent / "fixtures" / "openpi" / "pi05_dummy"
STEP = FIXTURE / "checkpoint" / "100"
CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")


@pytest.fixture(scope="module")
def params():
    return read_params(STEP)


@pytest.fixture(scope="module")
def policy(params):
    return load_policy(params, infer_config(params))


@pytest.fixture(scope="module")
def inputs():
    return dict(np.load(FIXTURE / "inputs.npz"))


def observation(inputs) -> dict:
    images = np.stack([inputs[f"image_{c}_uint8"] for c in CAMERAS], 1)  # (B, C, H, W, 3) uint8
    images = torch.from_numpy(images).permute(0, 1, 4, 2, 3).float() / 255.0 * 2.0 - 1.0  # as openpi: x / 255 * 2 - 1
    return {
        "images": images,
        "image_masks": torch.from_numpy(np.stack([inputs[f"image_mask_{c}"] for c in CAMERAS], 1)),
        "tokens": torch.from_numpy(inputs["tokenized_prompt"].astype(np.int64)),
        "token_mask": torch.from_numpy(inputs["tokenized_prompt_mask"]),
    }


def test_the_step_directory_is_recognized_and_the_config_read_from_its_shapes(params):
    assert is_openpi_checkpoint(STEP) and is_openpi_checkpoint(STEP / "params") and not is_openpi_checkpoint(FIXTURE)
    c = infer_config(params)
    # fixture.json: Gemma "dummy" (64 wide, 4 deep, mlp 128, 8 heads, 1 KV head, head_dim 16), SigLIP mu/14 at depth 2
    assert (c.width, c.depth, c.mlp_dim, c.num_heads, c.num_kv_heads, c.head_dim) == (64, 4, 128, 8, 1, 16)
    assert (c.expert_width, c.expert_mlp_dim, c.vocab_size, c.action_dim, c.num_experts) == (64, 128, 1024, 32, 0)
    assert (c.image_size, c.patch_size, c.vit_width, c.vit_depth, c.vit_heads, c.vit_mlp_dim) == (224, 14, 32, 2, 2, 128)
    assert c.tokens_per_image == 256 and c.prefix_len == 3 * 256 + 200


def test_the_prefix_matches_openpi(policy, inputs):
    want = np.load(FIXTURE / "intermediates.npz")
    with torch.no_grad():
        x, mask = policy.embed_prefix(**observation(inputs))
        out, k, v = policy.encode_prefix(x, mask)
    np.testing.assert_array_equal(mask.numpy(), want["prefix_mask"])
    np.testing.assert_allclose(x.numpy(), want["prefix_tokens"], atol=2e-5, rtol=1e-4)
    valid = want["prefix_mask"]
    np.testing.assert_allclose(out.numpy()[valid], want["prefix_out_final_norm"][valid], atol=2e-4, rtol=1e-3)
    # openpi's cache is (layers, B, P, kv_heads, head_dim); ours (layers, B, kv_heads, P, head_dim). At padded
    # positions the two differ on purpose (openpi's padded queries see nothing, ours the valid prefix): no key reads them.
    for ours, theirs in ((k, want["kv_cache_k"]), (v, want["kv_cache_v"])):
        np.testing.assert_allclose(ours.permute(0, 1, 3, 2, 4).numpy()[:, valid], theirs[:, valid], atol=2e-4, rtol=1e-3)


@pytest.mark.parametrize("steps", [1, 2, 10])
def test_sampled_actions_match_openpi(policy, inputs, steps):
    want = np.load(FIXTURE / "outputs.npz")[f"actions_steps{steps}"]
    got, routing = policy.sample_actions(observation(inputs), torch.from_numpy(inputs["noise"]), steps)
    assert routing is None  # dense pi0.5: no router
    scale = np.abs(want).max()
    assert np.abs(got.numpy() - want).max() <= 1e-4 * scale, np.abs(got.numpy() - want).max()


def test_norm_stats_are_read_from_the_assets(params):
    asset_id, state, actions = read_norm_stats(STEP)
    # the stats cover the robot's real 14 dimensions; the model's 32 are padded
    assert asset_id == "oracle_dummy" and state.q01.shape == (14,) and actions.q99.shape == (14,)
    assert np.all(state.q01 <= state.q99)


def test_a_leaf_the_model_does_not_have_is_named(params):
    extra = {**params, "PaliGemma/llm/layers/attn/surprise/w": np.zeros(3, np.float32)}
    with pytest.raises(OpenpiImportError, match="not mapped onto the model: PaliGemma/llm/layers/attn/surprise/w"):
        load_policy(extra, infer_config(params))


def test_a_missing_leaf_is_named(params):
    lacking = {k: v for k, v in params.items() if k != "time_mlp_out/bias"}
    with pytest.raises(OpenpiImportError, match="no leaf time_mlp_out/bias"):
        load_policy(lacking, infer_config(params))


def test_a_wrongly_shaped_leaf_is_refused(params):
    bad = {**params, "action_out_proj/bias": np.zeros(31, np.float32)}
    with pytest.raises(OpenpiImportError, match=r"action_out_proj.bias \(31,\) \(model \(32,\)\)"):
        load_policy(bad, infer_config(params))


def test_adamoe_trees_are_refused_by_name(params):
    with pytest.raises(OpenpiImportError, match="AdaMoE"):
        infer_config({**params, "PaliGemma/llm/global_router_1/scale_adapter/kernel": np.zeros((2, 2), np.float32)})


def test_lora_factors_are_merged_into_their_weights(params):
    rng = np.random.default_rng(0)
    w = "PaliGemma/llm/layers/attn/q_einsum_1/w"  # (depth, heads, width, hd)
    d, n, width, hd = params[w].shape
    a, b = rng.normal(size=(d, n, width, 2)).astype(np.float32), rng.normal(size=(d, n, 2, hd)).astype(np.float32)
    ffn = "PaliGemma/llm/layers/mlp_1/linear"  # (depth, hidden, width)
    fa, fb = rng.normal(size=(d, params[ffn].shape[1], 3)).astype(np.float32), rng.normal(size=(d, 3, width)).astype(np.float32)
    merged = merge_lora({**params, w[:-2] + "/lora_a": a, w[:-2] + "/lora_b": b, ffn + "_lora_a": fa, ffn + "_lora_b": fb})
    assert set(merged) == set(params)
    np.testing.assert_allclose(merged[w], params[w] + a @ b, rtol=1e-6)
    np.testing.assert_allclose(merged[ffn], params[ffn] + fa @ fb, rtol=1e-6)


def test_a_folder_without_params_is_refused_with_what_to_give(tmp_path):
    shutil.copytree(STEP / "assets", tmp_path / "assets")
    with pytest.raises(OpenpiImportError, match=r"no Orbax params tree .*give the checkpoint's <step> directory"):
        read_params(tmp_path)


# --- KinRT's routed MoE (the public KinRT code, run the same way: tests/fixtures/openpi/kinrt_dummy/README.md) ---

KINRT = Path(__file__).parent / "fixtures" / "openpi" / "kinrt_dummy"


@pytest.fixture(scope="module")
def kinrt():
    params = read_params(KINRT / "checkpoint" / "100")
    return params, load_policy(params, infer_config(params))


def test_the_kinrt_tree_gives_four_experts_and_the_two_layer_router(kinrt):
    c = kinrt[1].cfg
    assert (c.num_experts, c.top_k, c.router_type, c.router_hidden, c.depth) == (4, 1, "mlp", 64, 2)


def test_kinrt_routes_and_acts_as_the_public_code(kinrt):
    inputs, want = dict(np.load(KINRT / "inputs.npz")), np.load(KINRT / "outputs.npz")
    router = np.load(KINRT / "intermediates.npz")
    obs = observation(inputs)
    for steps in (1, 10):
        got, (logits, probs, weights) = kinrt[1].sample_actions(obs, torch.from_numpy(inputs["noise"]), steps)
        # the public code's choice, one per observation for every layer and step: [3, 0, 3, 2, 1], each expert used
        np.testing.assert_array_equal(weights.argmax(-1).numpy(), router["router_top_index"])
        np.testing.assert_allclose(probs.numpy(), router["router_probs"], atol=1e-5)
        np.testing.assert_allclose(logits.numpy(), router["router_logits"], atol=1e-4, rtol=1e-4)
        reference = want[f"actions_steps{steps}"]
        assert np.abs(got.numpy() - reference).max() <= 1e-4 * np.abs(reference).max()


# --- openpi's pi0 (state token first in the suffix, action-time MLP, plain RMSNorm): tests/fixtures/openpi/pi0_dummy ---

PI0 = Path(__file__).parent / "fixtures" / "openpi" / "pi0_dummy"


@pytest.fixture(scope="module")
def pi0():
    params = read_params(PI0 / "checkpoint" / "100")
    return load_policy(params, infer_config(params))


def test_a_pi0_tree_is_read_as_pi0(pi0):
    c = pi0.cfg
    assert (c.architecture, c.state_mode, c.norm_mode, c.max_tokens, c.depth, c.action_dim) == ("pi0", "linear", "zscore", 48, 2, 32)
    assert c.prefix_len == 3 * 256 + 48 + 1 and not c.prefix_state_token  # the cache ends with the suffix state token's K/V


def test_pi0_acts_as_openpi(pi0):
    inputs, want = dict(np.load(PI0 / "inputs.npz")), np.load(PI0 / "outputs.npz")
    obs = {**observation(inputs), "state": torch.from_numpy(inputs["state"])}  # normalized, zero-padded to 32 as openpi feeds it
    inter = np.load(PI0 / "intermediates.npz")
    with torch.no_grad():
        x, mask = pi0.embed_prefix(**obs)
        out, k, v = pi0.encode_prefix(x, mask)
    valid = inter["prefix_mask"]
    np.testing.assert_allclose(out.numpy()[valid], inter["prefix_out_final_norm"][valid], atol=2e-4, rtol=1e-3)
    for steps in (1, 2, 10):
        got, _ = pi0.sample_actions(obs, torch.from_numpy(inputs["noise"]), steps)
        reference = want[f"actions_steps{steps}"]
        assert np.abs(got.numpy() - reference).max() <= 1e-4 * np.abs(reference).max(), steps
    moved = {**obs, "state": obs["state"] + 0.5}  # and the state token is really read
    assert not torch.allclose(
        pi0.sample_actions(moved, torch.from_numpy(inputs["noise"]), 2)[0], pi0.sample_actions(obs, torch.from_numpy(inputs["noise"]), 2)[0]
    )
