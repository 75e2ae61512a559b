"""`kinrt-edge export` of an openpi JAX checkpoint (the oracle fixture): recognized and named, exported to a bundle whose
ONNX graphs, run by the edge runtime, give openpi's own actions; the 32 padded action dimensions drive 14 joints."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from export.checkpoint_sources import SourceKind, detect
from kinrt_edge.cli import app
from kinrt_edge.core.errors import ExportError
from kinrt_edge.core.graph_io import PREFIX_OUTPUTS, expert_feed
from kinrt_edge.core.joints import JOINT_NAMES
from kinrt_edge.core.manifest_schema import validate
from kinrt_edge.runtime.policy import Policy

FIXTURE = Path(__file__).parent / "fixtures" / "openpi" / "pi05_dummy"
STEP = FIXTURE / "checkpoint" / "100"
CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")


@pytest.fixture(scope="module")
def openpi_bundle(tmp_path_factory, sp_model):
    out = tmp_path_factory.mktemp("openpi") / "bundle"
    args = ["export", str(STEP), "-o", str(out), "--tokenizer", str(sp_model), "--parity-samples", "1"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    return out, result.output


def test_the_source_kind_is_recognized_and_said(openpi_bundle, tmp_path):
    _, output = openpi_bundle
    assert "openpi / KinRT JAX checkpoint (Orbax params)" in output
    assert "dense pi0.5: SigLIP 32 wide x 2 (patch 14, 224 px), prefix 64 x 4" in output  # what was found, in one line
    assert detect(STEP).kind is SourceKind.OPENPI_JAX
    (tmp_path / "model.safetensors").write_bytes(b"")
    assert detect(tmp_path / "model.safetensors").kind is SourceKind.OPENPI_PYTORCH
    with pytest.raises(ExportError, match="its newest step is .*100: export that"):
        detect(FIXTURE / "checkpoint")  # the run folder, not a step


def test_an_openpi_checkpoint_without_its_tokenizer_is_refused_with_what_to_pass(tmp_path):
    result = CliRunner().invoke(app, ["export", str(STEP), "-o", str(tmp_path / "b")])
    assert result.exit_code != 0 and "pass --tokenizer paligemma_tokenizer.model" in result.output
    assert not (tmp_path / "b").exists()


def test_the_bundle_records_the_models_32_dims_and_the_robots_14(openpi_bundle):
    manifest = json.loads((openpi_bundle[0] / "manifest.json").read_text())
    assert manifest["config"]["action_dim"] == 32 and manifest["joint_names"] == list(JOINT_NAMES)
    assert manifest["config"]["vocab_size"] == 1024 and manifest["tokenizer"]["type"] == "sentencepiece"
    assert manifest["checkpoint_extra"]["source"]["asset_id"] == "oracle_dummy"
    assert manifest["parity"]["end_to_end_max_abs_err"] <= 1e-4


def run_graphs(bundle: Path, fixture: Path) -> tuple[list[int], np.ndarray]:
    """The bundle's prefix graph and chosen expert graph on the fixture's observations: (experts, actions (B, H, 32))."""
    inputs = dict(np.load(fixture / "inputs.npz"))
    policy = Policy.load(bundle, threads=1)
    chosen, chunks = [], []
    for b in range(len(inputs["noise"])):  # the graphs take one observation
        images = np.stack([inputs[f"image_{c}_uint8"][b] for c in CAMERAS]).transpose(0, 3, 1, 2).astype(np.float32) / 255 * 2 - 1
        feed = {
            "images": images,
            "image_masks": np.array([inputs[f"image_mask_{c}"][b] for c in CAMERAS]),
            "tokens": inputs["tokenized_prompt"][b].astype(np.int64),
            "token_mask": inputs["tokenized_prompt_mask"][b],
        }
        k, v, mask, _, expert = policy.prefix.run(list(PREFIX_OUTPUTS), feed)
        chunks.append(policy.run_expert(int(expert), expert_feed(inputs["noise"][b], k, v, mask)))
        chosen.append(int(expert))
    return chosen, np.stack(chunks)


def test_the_exported_graphs_give_openpis_actions(openpi_bundle):
    want = np.load(FIXTURE / "outputs.npz")["actions_steps10"]
    _, actions = run_graphs(openpi_bundle[0], FIXTURE)
    assert np.abs(actions - want).max() <= 1e-4 * np.abs(want).max()


def test_a_kinrt_checkpoint_exports_to_graphs_that_route_and_act_as_the_public_code(tmp_path, sp_model):
    kinrt = FIXTURE.parent / "kinrt_dummy"
    args = ["export", str(kinrt / "checkpoint" / "100"), "-o", str(tmp_path / "b"), "--tokenizer", str(sp_model), "--parity-samples", "1"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    chosen, actions = run_graphs(tmp_path / "b", kinrt)
    assert chosen == np.load(kinrt / "intermediates.npz")["router_top_index"].tolist()  # [3, 0, 3, 2, 1]: every expert graph
    want = np.load(kinrt / "outputs.npz")["actions_steps10"]
    assert np.abs(actions - want).max() <= 1e-4 * np.abs(want).max()


def test_a_chunk_drives_the_14_joints(openpi_bundle):
    policy = Policy.load(openpi_bundle[0], threads=1)
    images = {c: np.full((48, 64, 3), 90 + 40 * i, np.uint8) for i, c in enumerate(CAMERAS)}
    out = policy.infer(images, "Put the pill box into the center of the notebook.", np.zeros(14, np.float32), seed=0)
    assert out.normalized_actions.shape == (50, 32) and out.actions.shape == (50, 14) and np.isfinite(out.actions).all()


def test_stats_for_another_robot_are_refused(tmp_path, sp_model):
    step = tmp_path / "100"
    shutil.copytree(STEP, step)
    stats_file = step / "assets" / "oracle_dummy" / "norm_stats.json"
    stats = json.loads(stats_file.read_text())
    for part in stats["norm_stats"].values():
        for key in part:
            part[key] = part[key][:7]  # a one-arm robot
    stats_file.write_text(json.dumps(stats))
    result = CliRunner().invoke(app, ["export", str(step), "-o", str(tmp_path / "b"), "--tokenizer", str(sp_model)])
    assert result.exit_code != 0 and "cover 7 state and 7 action dimensions" in result.output


def test_a_pi0_checkpoint_exports_to_graphs_that_act_as_openpi(tmp_path, sp_model):
    """pi0's state token sees only the prefix and itself: the prefix graph appends its K/V to the cache, and the expert
    graphs run the actions alone against it (exact: the same attention as openpi's joint suffix)."""
    pi0 = FIXTURE.parent / "pi0_dummy"
    args = ["export", str(pi0 / "checkpoint" / "100"), "-o", str(tmp_path / "b"), "--tokenizer", str(sp_model), "--parity-samples", "1"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    manifest = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert manifest["config"]["architecture"] == "pi0" and manifest["tokenizer"]["format"] == "pi0"
    validate(manifest)
    inputs = dict(np.load(pi0 / "inputs.npz"))
    want = np.load(pi0 / "outputs.npz")["actions_steps10"]
    policy = Policy.load(tmp_path / "b", threads=1)
    for b in range(2):
        images = np.stack([inputs[f"image_{c}_uint8"][b] for c in CAMERAS]).transpose(0, 3, 1, 2).astype(np.float32) / 255 * 2 - 1
        feed = {
            "images": images,
            "image_masks": np.array([inputs[f"image_mask_{c}"][b] for c in CAMERAS]),
            "tokens": inputs["tokenized_prompt"][b].astype(np.int64),
            "token_mask": inputs["tokenized_prompt_mask"][b],
            "state": inputs["state"][b],  # normalized, zero-padded to 32, as openpi feeds it
        }
        k, v, mask, _, expert = policy.prefix.run(list(PREFIX_OUTPUTS), feed)
        actions = policy.run_expert(int(expert), expert_feed(inputs["noise"][b], k, v, mask))
        assert np.abs(actions - want[b]).max() <= 1e-4 * np.abs(want[b]).max()
    # and through the runtime: a 14-joint state in, z-scored and padded to 32 for the state token; 14 targets out
    out = policy.infer({c: np.full((48, 64, 3), 120, np.uint8) for c in CAMERAS}, "press the button", np.zeros(14, np.float32), seed=0)
    assert out.actions.shape == (50, 14) and np.isfinite(out.actions).all()
