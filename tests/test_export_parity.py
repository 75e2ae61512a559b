"""torch vs the exported bundle on the tiny preset: folding, unrolled denoising, routing, end to end."""

from __future__ import annotations

import shutil

import numpy as np
import onnxruntime as ort
import pytest
import torch

from export.checkpoint import load_checkpoint, random_checkpoint
from export.exporter import FP32_TOLERANCE, export_bundle, to_ir
from export.graphs import ExpertGraph, FoldedFFN, unfolded_reference
from export.parity import parity_samples
from kinrt_edge.core.errors import ExportError
from kinrt_edge.runtime.bundle import load_bundle
from kinrt_edge.runtime.policy import Policy


def random_observation(rng, cameras, state_stats):
    """Camera images of other sizes than the model's, a real prompt, a state inside the data range."""
    images = {name: rng.integers(0, 256, (rng.integers(40, 90), rng.integers(40, 90), 3), dtype=np.uint8) for name in cameras}
    state = (state_stats.q01 + rng.uniform(0, 1, state_stats.q01.shape) * (state_stats.q99 - state_stats.q01)).astype(np.float32)
    return images, state


def torch_reference(ckpt, policy: Policy, images, prompt, state, seed, expert=None):
    """The training-side path on the runtime's own preprocessed inputs: unfolded MoE, torch Euler loop."""
    feed = policy.prefix_inputs(images, prompt, state)
    obs = {k: torch.from_numpy(v)[None] for k, v in feed.items()}
    obs.setdefault("state", None)
    noise = torch.from_numpy(policy.noise(seed))[None]
    normalized, routing = ckpt.model.sample_actions(obs, noise, policy.manifest.steps, force_expert=expert)
    actions = policy.transform.joint_targets(normalized[0].numpy(), state)
    return normalized[0].numpy(), actions, int(routing[1][0].argmax())


def test_manifest_records_parity(tiny_bundle):
    parity = load_bundle(tiny_bundle).parity
    assert parity["router_agreement"] == 1.0
    assert parity["end_to_end_max_abs_err"] < FP32_TOLERANCE
    assert len(parity["expert_max_abs_err"]) == 4 and max(parity["expert_max_abs_err"]) < FP32_TOLERANCE
    print("export parity:", parity)


def test_runtime_matches_torch_end_to_end(tiny_checkpoint, tiny_bundle):
    ckpt, policy = load_checkpoint(tiny_checkpoint), Policy.load(tiny_bundle)
    rng = np.random.default_rng(123)
    worst, chosen = 0.0, set()
    for i in range(6):
        images, state = random_observation(rng, policy.manifest.camera_names, policy.state_stats)
        out = policy.infer(images, ["pick box", "press button", "handover pen"][i % 3], state, seed=i)
        ref_norm, ref_actions, ref_expert = torch_reference(
            ckpt, policy, images, ["pick box", "press button", "handover pen"][i % 3], state, i
        )
        assert out.expert == ref_expert
        worst = max(worst, float(np.abs(out.normalized_actions - ref_norm).max()))
        np.testing.assert_allclose(out.actions, ref_actions, atol=1e-4)
        chosen.add(out.expert)
    print(f"end-to-end max abs err {worst:.2e}, experts chosen {sorted(chosen)}")
    assert worst < FP32_TOLERANCE


@pytest.mark.parametrize("expert", range(4))
def test_every_expert_forced(tiny_checkpoint, tiny_bundle, expert):
    ckpt, policy = load_checkpoint(tiny_checkpoint), Policy.load(tiny_bundle)
    images, state = random_observation(np.random.default_rng(expert), policy.manifest.camera_names, policy.state_stats)
    out = policy.infer(images, "rotate screwdriver", state, seed=7, expert=expert)
    ref_norm, _, _ = torch_reference(ckpt, policy, images, "rotate screwdriver", state, 7, expert=expert)
    assert out.expert == expert
    err = float(np.abs(out.normalized_actions - ref_norm).max())
    print(f"expert {expert}: max abs err {err:.2e}")
    assert err < FP32_TOLERANCE


def test_experts_differ(tiny_bundle):
    """Forcing different experts must change the chunk, or the routed branch is not in the graphs."""
    policy = Policy.load(tiny_bundle)
    images, state = random_observation(np.random.default_rng(0), policy.manifest.camera_names, policy.state_stats)
    chunks = [policy.infer(images, "pick box", state, seed=0, expert=e).normalized_actions for e in range(4)]
    assert min(np.abs(chunks[i] - chunks[j]).max() for i in range(4) for j in range(i + 1, 4)) > 1e-2


def test_folded_ffn_equals_unfolded_moe():
    model = random_checkpoint("tiny", seed=3).model
    x = torch.randn(2, 50, model.cfg.expert_width)
    for layer in model.expert_layers:
        for e in range(model.cfg.num_experts):
            folded, ref = FoldedFFN(layer.ffn, e)(x), unfolded_reference(layer.ffn, e)(x)
            assert torch.allclose(folded, ref, atol=1e-5), float((folded - ref).abs().max())


@pytest.mark.parametrize(
    "rtc_max_delay, delay",
    [(0, 0), (0, 7), (5, 0), (5, 3)],
    ids=["plain", "inpainting", "prefix-conditioned-nothing-committed", "prefix-conditioned"],
)
def test_graph_denoising_equals_torch_euler_loop_step_by_step(rtc_max_delay, delay):
    ckpt = random_checkpoint("tiny", seed=5, rtc_max_delay=rtc_max_delay)
    model, steps = ckpt.model, 4
    sample = parity_samples(ckpt, 1, seed=9)[0]
    sample.delay = delay
    obs = sample.torch_obs()
    with torch.no_grad():
        k, v, mask, _ = model.prefix(**obs)
    graph = ExpertGraph(model, expert=2, steps=steps, trajectory=True).eval()
    feed = sample.expert_feed(k[:, 0].numpy(), v[:, 0].numpy(), mask[0].numpy())
    onnx_model = to_ir(graph, tuple(torch.from_numpy(x) for x in feed.values()), list(feed), ["actions", "trajectory"])
    import onnx_ir as ir

    session = ort.InferenceSession(ir.to_proto(onnx_model).SerializeToString(), providers=["CPUExecutionProvider"])
    _, trajectory = session.run(None, feed)
    noise = torch.from_numpy(sample.noise)[None]
    ref, _ = model.sample_actions(obs, noise, steps, force_expert=2, trajectory=True, **sample.torch_rtc())
    assert trajectory.shape == (steps + 1, *sample.noise.shape)
    for i in range(steps + 1):
        err = float(np.abs(trajectory[i] - ref[0, i].numpy()).max())
        assert err < FP32_TOLERANCE, f"step {i}: {err}"
    assert np.abs(trajectory[-1] - trajectory[0]).max() > 0.1  # the loop really moved
    np.testing.assert_array_equal(trajectory[-1][:delay], sample.action_prefix[:delay])  # the committed actions, exactly
    if delay:  # and what follows them is not the chunk that nothing committed gives
        plain, _ = model.sample_actions(obs, noise, steps, force_expert=2)
        assert np.abs(trajectory[-1][delay:] - plain[0, delay:].numpy()).max() > 1e-3


def test_top_k_above_one_is_refused(tmp_path):
    with pytest.raises(ExportError, match="top-1"):
        export_bundle(random_checkpoint("tiny", seed=0, top_k=2), tmp_path / "b")
    assert not (tmp_path / "b").exists()


def test_linear_state_and_linear_router_variant(tmp_path):
    """The other state form (one projected token) and the paper's single-linear router export with parity."""
    ckpt = random_checkpoint("tiny", seed=1, state_mode="linear", router_type="linear")
    manifest = export_bundle(ckpt, tmp_path / "b", steps=3, parity_count=3)
    assert manifest.parity["router_agreement"] == 1.0
    assert max(manifest.parity["expert_max_abs_err"]) < FP32_TOLERANCE
    names = [i.name for i in manifest.prefix.inputs]
    assert "state" in names
    out = Policy.load(tmp_path / "b").infer({"base_0_rgb": np.zeros((10, 20, 3), np.uint8)}, "pull bottle", np.zeros(14))
    assert out.actions.shape == (50, 14) and np.isfinite(out.actions).all()


def test_existing_bundle_needs_force(tiny_checkpoint, tiny_bundle, tmp_path):
    shutil.copytree(tiny_bundle, tmp_path / "b")  # an empty folder needs no --force (tests/test_hardening_export.py)
    with pytest.raises(ExportError, match="--force"):
        export_bundle(tiny_checkpoint, tmp_path / "b")


def test_prompt_too_long_is_a_clear_error(tiny_bundle):
    from kinrt_edge.core.errors import ObservationError

    policy = Policy.load(tiny_bundle)
    with pytest.raises(ObservationError, match="tokens"):
        policy.infer({"base_0_rgb": np.zeros((8, 8, 3), np.uint8)}, "x" * 500, np.zeros(14))


def test_release_empties_the_torch_weights_once_parity_has_its_references(tmp_path):
    """`release_model`: the export frees the torch model before ONNX Runtime loads the graphs (a full-size model and
    its graphs would not fit together), and parity still passes, from references computed before."""
    ckpt = random_checkpoint("tiny", seed=3)
    kept = random_checkpoint("tiny", seed=3)
    manifest = export_bundle(ckpt, tmp_path / "b", steps=2, parity_count=2, release_model=True)
    assert manifest.parity["end_to_end_max_abs_err"] <= FP32_TOLERANCE
    assert all(p.numel() == 0 for p in ckpt.model.parameters())  # emptied in place: whoever held them, nothing is left
    export_bundle(kept, tmp_path / "c", steps=2, parity_count=2)
    assert all(p.numel() > 0 for p in kept.model.parameters())  # not asked: a caller's model stays usable
