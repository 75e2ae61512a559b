"""Real-time chunking through the runtime: committed targets go into the expert graphs and come out as the chunk's
first actions; the rest continues them. Bundles exported before it still run, without commitments."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from export.checkpoint import random_checkpoint, save_checkpoint
from export.exporter import export_bundle
from export.torch_backend import TorchPolicy
from kinrt_edge.core.errors import BundleError, ObservationError
from kinrt_edge.core.graph_io import LEGACY_EXPERT_INPUTS
from kinrt_edge.core.joints import CAMERA_NAMES
from kinrt_edge.runtime.policy import Policy

BEFORE_RTC = Path(__file__).parent / "fixtures" / "bundle_before_rtc" / "bundle"  # exported at 7f503ea (its README)


@pytest.fixture(scope="module", params=[0, 6], ids=["inpainting", "prefix-conditioned"])
def exported(request, tmp_path_factory):
    folder = tmp_path_factory.mktemp("rtc")
    ckpt = random_checkpoint("tiny", seed=2, rtc_max_delay=request.param)
    save_checkpoint(ckpt, folder / "ckpt.pt")
    export_bundle(folder / "ckpt.pt", folder / "bundle", steps=3, parity_count=3)
    return folder, request.param


def observation(policy, seed=0):
    rng = np.random.default_rng(seed)
    S = policy.manifest.image_size
    images = {c: rng.integers(0, 256, (S, S, 3), dtype=np.uint8) for c in CAMERA_NAMES}
    state = policy.state_stats.unnormalize(rng.uniform(-0.8, 0.8, policy.manifest.robot_dim), policy.manifest.config.norm_mode)
    return images, "pick box", state


def test_the_manifest_says_how_the_graphs_continue_committed_actions(exported):
    folder, trained = exported
    manifest = Policy.load(folder / "bundle").manifest
    horizon = manifest.horizon
    want = {"method": "prefix_conditioning", "max_delay": trained} if trained else {"method": "inpainting", "max_delay": horizon - 1}
    assert manifest.rtc == want
    assert manifest.parity["end_to_end_max_abs_err"] <= 1e-4  # parity samples 1, 2 commit actions; 0 commits none


def test_the_chunk_starts_with_the_committed_targets_and_continues_them(exported):
    policy = Policy.load(exported[0] / "bundle")
    images, prompt, state = observation(policy)
    plain = policy.infer(images, prompt, state, seed=3)
    committed = plain.actions[:5] + 0.05  # five targets the robot will run, not those the model would sample
    out = policy.infer(images, prompt, state, seed=3, committed=committed)
    np.testing.assert_allclose(out.actions[:5], committed, atol=2e-5)  # normalized and back, in float32
    assert np.abs(out.actions[5:] - plain.actions[5:]).max() > 1e-4  # the rest depends on what was committed
    nothing = policy.infer(images, prompt, state, seed=3, committed=np.zeros((0, policy.manifest.robot_dim)))
    np.testing.assert_array_equal(nothing.actions, plain.actions)  # delay 0: the chunk of old


def test_torch_continues_committed_targets_as_the_graphs_do(exported):
    folder, _ = exported
    policy = Policy.load(folder / "bundle")
    reference = TorchPolicy(folder / "ckpt.pt", steps=policy.manifest.steps)
    images, prompt, state = observation(policy, seed=1)
    committed = policy.infer(images, prompt, state, seed=4).actions[:3] - 0.02
    ours = policy.infer(images, prompt, state, seed=4, committed=committed)
    theirs = reference.infer(images, prompt, state, seed=4, committed=committed)
    np.testing.assert_allclose(ours.normalized_actions, theirs.normalized_actions, atol=1e-4)


def test_commitments_beyond_the_maximum_or_of_the_wrong_shape_are_refused(exported):
    policy = Policy.load(exported[0] / "bundle")
    images, prompt, state = observation(policy)
    D = policy.manifest.robot_dim
    with pytest.raises(ObservationError, match=rf"takes at most {policy.max_delay}"):
        policy.infer(images, prompt, state, committed=np.zeros((policy.max_delay + 1, D)))
    with pytest.raises(ObservationError, match=r"need \(2, 14\) finite targets"):
        policy.infer(images, prompt, state, committed=np.zeros((2, D - 1)))
    with pytest.raises(ObservationError, match="finite"):
        policy.infer(images, prompt, state, committed=np.full((2, D), np.nan))


def test_an_edited_rtc_entry_is_refused(exported, tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(exported[0] / "bundle", bundle)
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["rtc"]["max_delay"] = 2 if manifest["rtc"]["max_delay"] != 2 else 3
    (bundle / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError):  # sealed in the contract digest (and, when trained, tied to the config)
        Policy.load(bundle, verify=False)


def test_a_bundle_from_before_rtc_runs_without_commitments():
    policy = Policy.load(BEFORE_RTC)
    assert policy.manifest.rtc is None and [i.name for i in policy.experts[0].get_inputs()] == list(LEGACY_EXPERT_INPUTS)
    images, prompt, state = observation(policy)
    assert policy.max_delay == 0
    assert np.isfinite(policy.infer(images, prompt, state, seed=0).actions).all()
    with pytest.raises(ObservationError, match="exported before real-time chunking"):
        policy.infer(images, prompt, state, committed=np.zeros((2, policy.manifest.robot_dim)))
