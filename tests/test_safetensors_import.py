"""openpi PyTorch and LeRobot pi0.5 and pi0 checkpoints of the oracles' weights (written by openpi's own converter and by
LeRobot's save_pretrained: tests/fixtures/openpi/pi05_dummy_{pytorch,lerobot}/README.md, pi0_dummy_{pytorch,lerobot}/)
import to exactly the model the Orbax tree gives, and act as openpi does."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from export import openpi_checkpoint, safetensors_checkpoint
from export.checkpoint_sources import SourceKind, detect
from export.openpi_checkpoint import OpenpiImportError
from kinrt_edge.core.transforms import NormStats

FIXTURES = Path(__file__).parent / "fixtures" / "openpi"
ORACLES = {"pi05": FIXTURES / "pi05_dummy", "pi0": FIXTURES / "pi0_dummy"}  # openpi's JAX runs: Orbax tree, inputs, outputs
SOURCES = {
    ("pi05", "openpi PyTorch"): FIXTURES / "pi05_dummy_pytorch",
    ("pi05", "LeRobot"): FIXTURES / "pi05_dummy_lerobot" / "pretrained_model",
    ("pi0", "openpi PyTorch"): FIXTURES / "pi0_dummy_pytorch",
    ("pi0", "LeRobot"): FIXTURES / "pi0_dummy_lerobot" / "pretrained_model",
}
EACH = pytest.mark.parametrize("arch, kind", list(SOURCES), ids=[f"{a}-{k.split()[0]}" for a, k in SOURCES])
# The oracles shrank SigLIP to mu/14 (2 heads, fixture.json); the loader knows only openpi's So400m/14 (16) by itself.
VIT_HEADS = json.loads((ORACLES["pi05"] / "fixture.json").read_text())["config"]["siglip"]["num_heads"]
CAMS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")


@pytest.fixture(scope="module")
def orbax_models():
    def read(oracle: Path):
        params = openpi_checkpoint.read_params(oracle / "checkpoint" / "100")
        return openpi_checkpoint.load_policy(params, openpi_checkpoint.infer_config(params))

    return {arch: read(oracle) for arch, oracle in ORACLES.items()}


def load(arch: str, kind: str):
    tensors, layout = safetensors_checkpoint.read_safetensors(SOURCES[arch, kind])
    config = safetensors_checkpoint.infer_config(tensors, layout, vit_heads=VIT_HEADS)
    return safetensors_checkpoint.load_policy(tensors, config), layout


def observation(inputs: dict[str, np.ndarray], pi0: bool) -> dict[str, torch.Tensor]:
    """openpi's model inputs as this model takes them (pi0: the state too, z-scored and zero-padded to 32 as openpi feeds it)."""
    images = torch.from_numpy(np.stack([inputs[f"image_{c}_uint8"] for c in CAMS], 1)).permute(0, 1, 4, 2, 3).float() / 255 * 2 - 1
    obs = {
        "images": images,
        "image_masks": torch.from_numpy(np.stack([inputs[f"image_mask_{c}"] for c in CAMS], 1)),
        "tokens": torch.from_numpy(inputs["tokenized_prompt"].astype(np.int64)),
        "token_mask": torch.from_numpy(inputs["tokenized_prompt_mask"]),
    }
    return {**obs, "state": torch.from_numpy(inputs["state"])} if pi0 else obs


def max_err(got: np.ndarray, want: np.ndarray) -> tuple[float, float]:
    """(max abs error, the tolerance the pi0.5 tests use: 1e-4 of the largest |action|)."""
    return float(np.abs(got - want).max()), 1e-4 * float(np.abs(want).max())


@EACH
def test_the_same_weights_give_the_same_model_as_the_orbax_tree(arch, kind, orbax_models):
    model, layout = load(arch, kind)
    orbax_model = orbax_models[arch]
    assert layout.kind == kind and model.cfg == orbax_model.cfg and model.cfg.architecture == arch
    ours, theirs = model.state_dict(), orbax_model.state_dict()
    assert set(ours) == set(theirs)
    for name in ours:  # the converters only reshape and transpose: every value is the same float
        assert torch.equal(ours[name], theirs[name]), name


@EACH
def test_it_acts_as_openpi(arch, kind):
    model, _ = load(arch, kind)
    inputs = dict(np.load(ORACLES[arch] / "inputs.npz"))
    got, _ = model.sample_actions(observation(inputs, arch == "pi0"), torch.from_numpy(inputs["noise"]), 10)
    err, tol = max_err(got.numpy(), np.load(ORACLES[arch] / "outputs.npz")["actions_steps10"])
    assert err <= tol, f"max abs error to openpi JAX {err:.2e} (tolerance {tol:.2e})"
    # and as the port that wrote the file, run on it (LeRobot: its model.sample_actions with the same masks)
    port = SOURCES[arch, kind] / "outputs_pytorch.npz" if kind == "openpi PyTorch" else SOURCES[arch, kind].parent / "outputs_lerobot.npz"
    err, tol = max_err(got.numpy(), np.load(port)["actions_steps10"])
    assert err <= tol, f"max abs error to {kind} {err:.2e} (tolerance {tol:.2e})"


@EACH
def test_norm_stats_come_with_the_checkpoint(arch, kind):
    _, layout = load(arch, kind)
    _, state, actions = safetensors_checkpoint.read_norm_stats(layout)
    _, want_state, want_actions = openpi_checkpoint.read_norm_stats(ORACLES[arch] / "checkpoint" / "100")
    for got, want in ((state, want_state), (actions, want_actions)):  # pi0 normalizes by mean/std, pi0.5 by the quantiles
        for field in NormStats.FIELDS:
            np.testing.assert_allclose(getattr(got, field), getattr(want, field), rtol=1e-6, err_msg=field)


@pytest.mark.parametrize("arch", list(ORACLES))
def test_sources_are_recognized(arch):
    assert detect(SOURCES[arch, "openpi PyTorch"]).kind is SourceKind.OPENPI_PYTORCH
    assert detect(SOURCES[arch, "openpi PyTorch"] / "model.safetensors").kind is SourceKind.OPENPI_PYTORCH
    assert detect(SOURCES[arch, "LeRobot"]).kind is SourceKind.LEROBOT
    assert detect(SOURCES[arch, "LeRobot"] / "model.safetensors").kind is SourceKind.LEROBOT


def test_pi0_takes_lerobots_prompt_length_and_normalization():
    """LeRobot's pi0 (policies/pi0, v0.4.4): tokenizer_max_length 48 and MEAN_STD for state and actions, as openpi's pi0;
    what its config.json says is what the import takes."""
    tensors, layout = safetensors_checkpoint.read_safetensors(SOURCES["pi0", "LeRobot"])
    assert (layout.config["tokenizer_max_length"], layout.config["normalization_mapping"]["STATE"]) == (48, "MEAN_STD")
    config = safetensors_checkpoint.infer_config(tensors, layout, vit_heads=VIT_HEADS)
    assert (config.architecture, config.state_mode, config.norm_mode, config.max_tokens) == ("pi0", "linear", "zscore", 48)
    quantiles = replace(layout, config={**layout.config, "normalization_mapping": {"STATE": "QUANTILES", "ACTION": "QUANTILES"}})
    assert safetensors_checkpoint.infer_config(tensors, quantiles, vit_heads=VIT_HEADS).norm_mode == "quantile"
    mixed = replace(layout, config={**layout.config, "normalization_mapping": {"STATE": "MEAN_STD", "ACTION": "MIN_MAX"}})
    with pytest.raises(OpenpiImportError, match="normalization_mapping STATE 'MEAN_STD', ACTION 'MIN_MAX'"):
        safetensors_checkpoint.infer_config(tensors, mixed, vit_heads=VIT_HEADS)


def test_a_type_the_tensors_contradict_is_refused():
    tensors, layout = safetensors_checkpoint.read_safetensors(SOURCES["pi0", "LeRobot"])
    lying = replace(layout, config={**layout.config, "type": "pi05"})
    with pytest.raises(OpenpiImportError, match="says type 'pi05' but the tensors are pi0's"):
        safetensors_checkpoint.infer_config(tensors, lying, vit_heads=VIT_HEADS)


def test_a_variant_that_does_not_fit_the_weights_is_refused(tmp_path):
    tensors, layout = safetensors_checkpoint.read_safetensors(SOURCES["pi05", "openpi PyTorch"])
    lying = safetensors_checkpoint.Layout(layout.kind, layout.weights, {**layout.config, "paligemma_variant": "gemma_2b"})
    with pytest.raises(OpenpiImportError, match="says paligemma_variant 'gemma_2b' .* but the weights are 64 wide"):
        safetensors_checkpoint.infer_config(tensors, lying)


def test_a_vision_tower_other_than_so400m_needs_its_head_count():
    tensors, layout = safetensors_checkpoint.read_safetensors(SOURCES["pi05", "LeRobot"])
    with pytest.raises(OpenpiImportError, match=r"is not openpi's SigLIP So400m/14 .*pass --vit-heads N"):
        safetensors_checkpoint.infer_config(tensors, layout)


def test_a_lerobot_folder_exports_to_a_bundle_that_acts_as_openpi(tmp_path, sp_model):
    from typer.testing import CliRunner

    from kinrt_edge.cli import app

    folder = SOURCES["pi05", "LeRobot"]
    args = ["export", str(folder), "-o", str(tmp_path / "b"), "--tokenizer", str(sp_model), "--vit-heads", str(VIT_HEADS)]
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


@EACH
def test_an_unexpected_tensor_is_named(arch, kind):
    tensors, layout = safetensors_checkpoint.read_safetensors(SOURCES[arch, kind])
    config = safetensors_checkpoint.infer_config(tensors, layout, vit_heads=VIT_HEADS)
    with pytest.raises(OpenpiImportError, match="not mapped onto the model: surprise.weight"):
        safetensors_checkpoint.load_policy({**tensors, "surprise.weight": np.zeros(1, np.float32)}, config)


# a pi0.5 tensor in a pi0 file is left over; a missing pi0 one is named (a norm weight, an action-time MLP bias)
@pytest.mark.parametrize("kind", ["openpi PyTorch", "LeRobot"])
@pytest.mark.parametrize(
    "extra, missing",
    [
        ("time_mlp_in.weight", None),
        ("paligemma_with_expert.gemma_expert.model.norm.dense.weight", None),
        (None, "paligemma_with_expert.gemma_expert.model.layers.1.post_attention_layernorm.weight"),
        (None, "action_time_mlp_out.bias"),
    ],
)
def test_a_pi0_tensor_too_many_or_too_few_is_named(kind, extra, missing):
    tensors, layout = safetensors_checkpoint.read_safetensors(SOURCES["pi0", kind])
    config = safetensors_checkpoint.infer_config(tensors, layout, vit_heads=VIT_HEADS)
    if extra:
        with pytest.raises(OpenpiImportError, match=f"1 checkpoint leaves are not mapped onto the model: {re.escape(extra)}$"):
            safetensors_checkpoint.load_policy({**tensors, extra: np.zeros((64, 64), np.float32)}, config)
    else:
        with pytest.raises(OpenpiImportError, match=f"has no tensor {re.escape(missing)}:"):
            safetensors_checkpoint.load_policy({k: v for k, v in tensors.items() if k != missing}, config)


def test_a_pi0_tensor_of_the_wrong_shape_is_named():
    tensors, layout = safetensors_checkpoint.read_safetensors(SOURCES["pi0", "LeRobot"])
    config = safetensors_checkpoint.infer_config(tensors, layout, vit_heads=VIT_HEADS)
    narrow = {**tensors, "state_proj.weight": tensors["state_proj.weight"][:, :14]}  # a state_proj for an unpadded 14-D state
    with pytest.raises(OpenpiImportError, match=r"state_proj.weight \(64, 14\) \(model \(64, 32\)\)"):
        safetensors_checkpoint.load_policy(narrow, config)


def test_a_lerobot_pi0_folder_exports_to_a_bundle_that_acts_as_openpi(tmp_path, sp_model):
    """LeRobot's pi0 reads the state through state_proj, zero-padded to max_state_dim (32): not in the prompt, which is
    openpi's pi0 form; the bundle's graphs give openpi's actions, and its runtime unnormalizes as LeRobot's postprocessor."""
    from export import checkpoint_sources as sources
    from export.exporter import export_bundle
    from kinrt_edge.core.graph_io import PREFIX_OUTPUTS, expert_feed
    from kinrt_edge.runtime.policy import Policy

    ckpt = sources.load_source(sources.detect(SOURCES["pi0", "LeRobot"]), action_mode="absolute", vit_heads=VIT_HEADS)
    assert "prompt_state_dim" not in ckpt.extra["source"]  # LeRobot's prompt padding is pi0.5's: pi0 has no state in its prompt
    manifest = export_bundle(ckpt, tmp_path / "b", parity_count=2, tokenizer=sp_model)
    assert manifest.parity["samples"] == 2 and manifest.parity["end_to_end_max_abs_err"] <= 1e-4
    spec = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert spec["config"]["architecture"] == "pi0" and spec["config"]["norm_mode"] == "zscore"
    assert spec["tokenizer"]["format"] == "pi0" and "state_dim" not in spec["tokenizer"]
    policy = Policy.load(tmp_path / "b", threads=1)
    inputs, want = dict(np.load(ORACLES["pi0"] / "inputs.npz")), np.load(ORACLES["pi0"] / "outputs.npz")["actions_steps10"]
    for b in range(2):
        feed = {
            "images": np.stack([inputs[f"image_{c}_uint8"][b] for c in CAMS]).transpose(0, 3, 1, 2).astype(np.float32) / 255 * 2 - 1,
            "image_masks": np.array([inputs[f"image_mask_{c}"][b] for c in CAMS]),
            "tokens": inputs["tokenized_prompt"][b].astype(np.int64),
            "token_mask": inputs["tokenized_prompt_mask"][b],
            "state": inputs["state"][b],
        }
        k, v, mask, _, expert = policy.prefix.run(list(PREFIX_OUTPUTS), feed)
        actions = policy.run_expert(int(expert), expert_feed(inputs["noise"][b], k, v, mask))
        err, tol = max_err(actions, want[b])
        assert err <= tol, f"sample {b}: bundle vs openpi JAX max abs error {err:.2e} (tolerance {tol:.2e})"
    # the runtime's state: z-scored by LeRobot's statistics and zero-padded to 32, as LeRobot's prepare_state pads it
    raw = inputs["state_raw"][0]
    feed = policy.transform.prefix_inputs({c: np.full((48, 64, 3), 120, np.uint8) for c in CAMS}, "press the button", raw)
    np.testing.assert_allclose(feed["state"], inputs["state"][0], atol=1e-5)
    # and its targets: LeRobot's postprocessor (MEAN_STD unnormalizer) applied to LeRobot's own chunk
    lerobot = np.load(SOURCES["pi0", "LeRobot"].parent / "outputs_lerobot.npz")
    targets = policy.transform.joint_targets(lerobot["predict_action_chunk_steps10"][0], raw)
    np.testing.assert_allclose(targets, lerobot["predict_action_chunk_steps10_unnormalized"][0], atol=1e-5)
