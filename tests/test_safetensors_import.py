"""openpi PyTorch and LeRobot pi0.5 checkpoints of the oracle's weights (written by openpi's own converter and by
LeRobot's save_pretrained: tests/fixtures/openpi/pi05_dummy_{pytorch,lerobot}/README.md) import to exactly the model the
Orbax tree gives, and act as openpi does."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from export import openpi_checkpoint, safetensors_checkpoint
from export.openpi_checkpoint import OpenpiImportError
from export.sources import SourceKind, detect

FIXTURES = Path(__file__).parent / "fixtures" / "openpi"
ORACLE = FIXTURES / "pi05_dummy"
SOURCES = {"openpi PyTorch": FIXTURES / "pi05_dummy_pytorch", "LeRobot": FIXTURES / "pi05_dummy_lerobot" / "pretrained_model"}
# The oracle shrank SigLIP to mu/14 (2 heads, fixture.json); the loader knows only openpi's So400m/14 (16) by itself.
VIT_HEADS = json.loads((ORACLE / "fixture.json").read_text())["config"]["siglip"]["num_heads"]


@pytest.fixture(scope="module")
def orbax_model():
    params = openpi_checkpoint.read_params(ORACLE / "checkpoint" / "100")
    return openpi_checkpoint.load_policy(params, openpi_checkpoint.infer_config(params))


def load(kind: str):
    tensors, layout = safetensors_checkpoint.read_safetensors(SOURCES[kind])
    config = safetensors_checkpoint.infer_config(tensors, layout, vit_heads=VIT_HEADS)
    return safetensors_checkpoint.load_policy(tensors, config), layout


@pytest.mark.parametrize("kind", list(SOURCES))
def test_the_same_weights_give_the_same_model_as_the_orbax_tree(kind, orbax_model):
    model, layout = load(kind)
    assert layout.kind == kind and model.cfg == orbax_model.cfg
    ours, theirs = model.state_dict(), orbax_model.state_dict()
    assert set(ours) == set(theirs)
    for name in ours:  # the converters only reshape and transpose: every value is the same float
        assert torch.equal(ours[name], theirs[name]), name


@pytest.mark.parametrize("kind", list(SOURCES))
def test_it_acts_as_openpi(kind):
    model, _ = load(kind)
    inputs = dict(np.load(ORACLE / "inputs.npz"))
    cams = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
    images = torch.from_numpy(np.stack([inputs[f"image_{c}_uint8"] for c in cams], 1)).permute(0, 1, 4, 2, 3).float() / 255 * 2 - 1
    obs = {
        "images": images,
        "image_masks": torch.from_numpy(np.stack([inputs[f"image_mask_{c}"] for c in cams], 1)),
        "tokens": torch.from_numpy(inputs["tokenized_prompt"].astype(np.int64)),
        "token_mask": torch.from_numpy(inputs["tokenized_prompt_mask"]),
    }
    got, _ = model.sample_actions(obs, torch.from_numpy(inputs["noise"]), 10)
    jax_actions = np.load(ORACLE / "outputs.npz")["actions_steps10"]
    assert np.abs(got.numpy() - jax_actions).max() <= 1e-4 * np.abs(jax_actions).max()
    if kind == "openpi PyTorch":  # and as openpi's own PyTorch port, run on the same file
        port = np.load(SOURCES[kind] / "outputs_pytorch.npz")["actions_steps10"]
        assert np.abs(got.numpy() - port).max() <= 1e-4 * np.abs(port).max()


@pytest.mark.parametrize("kind", list(SOURCES))
def test_norm_stats_come_with_the_checkpoint(kind):
    _, layout = load(kind)
    _, state, actions = safetensors_checkpoint.read_norm_stats(layout)
    _, want_state, want_actions = openpi_checkpoint.read_norm_stats(ORACLE / "checkpoint" / "100")
    np.testing.assert_allclose(state.q01, want_state.q01, rtol=1e-6)
    np.testing.assert_allclose(actions.q99, want_actions.q99, rtol=1e-6)


def test_sources_are_recognized():
    assert detect(SOURCES["openpi PyTorch"]).kind is SourceKind.OPENPI_PYTORCH
    assert detect(SOURCES["openpi PyTorch"] / "model.safetensors").kind is SourceKind.OPENPI_PYTORCH
    assert detect(SOURCES["LeRobot"]).kind is SourceKind.LEROBOT
    assert detect(SOURCES["LeRobot"] / "model.safetensors").kind is SourceKind.LEROBOT


def test_a_variant_that_does_not_fit_the_weights_is_refused(tmp_path):
    tensors, layout = safetensors_checkpoint.read_safetensors(SOURCES["openpi PyTorch"])
    lying = safetensors_checkpoint.Layout(layout.kind, layout.weights, {**layout.config, "paligemma_variant": "gemma_2b"})
    with pytest.raises(OpenpiImportError, match="says paligemma_variant 'gemma_2b' .* but the weights are 64 wide"):
        safetensors_checkpoint.infer_config(tensors, lying)


def test_a_vision_tower_other_than_so400m_needs_its_head_count():
    tensors, layout = safetensors_checkpoint.read_safetensors(SOURCES["LeRobot"])
    with pytest.raises(OpenpiImportError, match=r"is not openpi's SigLIP So400m/14 .*pass --vit-heads N"):
        safetensors_checkpoint.infer_config(tensors, layout)


def test_a_lerobot_folder_exports_to_a_bundle_that_acts_as_openpi(tmp_path, sp_model):
    from typer.testing import CliRunner

    from kinrt_edge.cli import app

    args = ["export", str(SOURCES["LeRobot"]), "-o", str(tmp_path / "b"), "--tokenizer", str(sp_model), "--vit-heads", str(VIT_HEADS)]
    result = CliRunner().invoke(app, [*args, "--parity-samples", "1"])
    assert result.exit_code == 0, result.output
    assert "LeRobot pretrained_model" in result.output
    manifest = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert manifest["config"]["action_dim"] == 32 and len(manifest["joint_names"]) == 14
    assert manifest["checkpoint_extra"]["source"]["asset_id"] == "lerobot"
    # LeRobot writes the state zero-padded to max_state_dim (32) into the prompt (processor_pi05.py), openpi the robot's 14
    assert manifest["tokenizer"]["state_dim"] == 32
    from kinrt_edge.core.paligemma_tokenizer import state_bins
    from kinrt_edge.runtime.policy import Policy

    policy = Policy.load(tmp_path / "b", threads=1)
    state = np.linspace(-0.5, 0.5, 14).astype(np.float32)
    tokens, mask = policy.transform.prompt_tokens("pick up the pen", state)
    bins = " ".join(str(b) for b in state_bins(np.concatenate([state, np.zeros(18, np.float32)])))
    want = policy.transform.tokenizer.processor.encode(f"Task: pick up the pen, State: {bins};\nAction: ", add_bos=True)
    assert tokens[: mask.sum()].tolist() == want


def test_an_unexpected_tensor_is_named():
    tensors, layout = safetensors_checkpoint.read_safetensors(SOURCES["openpi PyTorch"])
    config = safetensors_checkpoint.infer_config(tensors, layout, vit_heads=VIT_HEADS)
    with pytest.raises(OpenpiImportError, match="not mapped onto the model: surprise.weight"):
        safetensors_checkpoint.load_policy({**tensors, "surprise.weight": np.zeros(1, np.float32)}, config)
