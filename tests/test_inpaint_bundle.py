"""`kinrt-edge add-inpainting`: a bundle exported before real-time chunking gets the in-graph inpainting of a fresh
export, by rewriting its own graphs: the same chunk at d = 0, torch's inpainting loop at d > 0, the weights untouched."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx_ir as ir
import onnxruntime as ort
import pytest
import torch
from typer.testing import CliRunner

from export import fusions
from export.checkpoint import random_checkpoint
from export.exporter import to_ir
from export.graphs import ExpertGraph
from export.inpaint_bundle import euler_chain, inpainting_graph
from export.parity import parity_samples
from kinrt_edge.cli import app
from kinrt_edge.core.errors import ExportError
from kinrt_edge.core.graph_io import LEGACY_EXPERT_INPUTS
from kinrt_edge.runtime.policy import Policy
from tests.test_real_time_chunking import BEFORE_RTC, observation

SHIPPED = Path(__file__).parents[1] / "kinrt_edge" / "assets" / "default_bundle"
STEPS = 4


class BeforeRTC(ExpertGraph):
    """An expert graph as kinrt-edge traced it before real-time chunking: four inputs, nothing committed."""

    def forward(self, noise, prefix_k, prefix_v, prefix_mask):
        return super().forward(noise, prefix_k, prefix_v, prefix_mask, torch.zeros_like(noise), None)


@pytest.fixture(scope="module")
def legacy_graph():
    """(the torch model, a parity sample, its prefix K/V, the fused four-input expert graph of expert 1)."""
    ckpt = random_checkpoint("tiny", seed=5)
    sample = parity_samples(ckpt, 1, seed=9)[0]
    with torch.no_grad():
        k, v, mask, _ = ckpt.model.prefix(**sample.torch_obs())
    cache = (k[:, 0].numpy(), v[:, 0].numpy(), mask[0].numpy())
    example = tuple(torch.from_numpy(a) for a in (sample.noise, *cache))
    model = to_ir(BeforeRTC(ckpt.model, expert=1, steps=STEPS).eval(), example, list(LEGACY_EXPERT_INPUTS), ["actions"])
    fusions.fuse(model)
    return ckpt.model, sample, cache, ir.to_proto(model)


@pytest.mark.parametrize("delay", [0, 3, 20, 49])
def test_the_rewritten_graph_inpaints_as_the_torch_euler_loop_does(legacy_graph, delay):
    model, sample, cache, proto = legacy_graph
    rewritten = inpainting_graph(proto.__deepcopy__(), STEPS, model.cfg.horizon)
    session = ort.InferenceSession(rewritten.SerializeToString(), providers=["CPUExecutionProvider"])
    committed = np.random.default_rng(delay).uniform(-1, 1, sample.noise.shape).astype(np.float32)
    feed = dict(zip(LEGACY_EXPERT_INPUTS, (sample.noise, *cache)))
    got = session.run(None, {**feed, "action_prefix": committed, "delay": np.asarray(delay, np.int64)})[0]
    with torch.no_grad():
        want = ExpertGraph(model, expert=1, steps=STEPS).eval()(
            *(torch.from_numpy(a) for a in (sample.noise, *cache, committed)), torch.tensor(delay)
        )
    assert float(np.abs(got - want.numpy()).max()) < 1e-5
    np.testing.assert_array_equal(got[:delay], committed[:delay])
    before = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, feed)[0]
    if delay == 0:
        np.testing.assert_array_equal(got, before)  # nothing committed: the graph of old, exactly
    else:
        assert np.abs(got[delay:] - before[delay:]).max() > 1e-3  # the free actions continue the committed ones


def test_a_graph_of_another_form_is_refused_with_what_differs(legacy_graph):
    _, _, _, proto = legacy_graph
    assert len(euler_chain(proto.graph, STEPS)) == STEPS + 1
    with pytest.raises(ExportError, match="step 4 of 5.*re-export it"):
        euler_chain(proto.graph, STEPS + 1)


def test_a_bundle_from_before_rtc_gets_inpainting_and_keeps_its_chunks_and_weights(tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(BEFORE_RTC, bundle)
    runner = CliRunner()
    assert runner.invoke(app, ["merge-experts", str(bundle)]).exit_code == 0  # the merged graph is rebuilt as well
    before = Policy.load(bundle)
    assert before.manifest.rtc is None and before.merged is not None
    images, prompt, state = observation(before)
    plain = before.infer(images, prompt, state, seed=3)
    result = runner.invoke(app, ["add-inpainting", str(bundle)])
    assert result.exit_code == 0, result.output
    after = Policy.load(bundle)  # verified against its manifest: hashes, IO, contract seal
    horizon = after.manifest.horizon
    assert after.manifest.rtc == {"method": "inpainting", "max_delay": horizon - 1} and after.merged is not None
    np.testing.assert_array_equal(after.infer(images, prompt, state, seed=3).actions, plain.actions)
    d = horizon // 2
    committed = plain.actions[:d] + 0.05
    out = after.infer(images, prompt, state, seed=3, committed=committed)
    np.testing.assert_allclose(out.actions[:d], committed, atol=2e-5)
    # one Euler step (this bundle's T): at t = 1 the noised commitment is the noise itself, so the free actions stay
    # (the torch test above checks that they continue the committed ones over several steps)
    np.testing.assert_array_equal(out.actions[d:], plain.actions[d:])
    old, new = (json.loads((root / "manifest.json").read_text())["files"] for root in (BEFORE_RTC, bundle))
    assert all(new[name] == entry for name, entry in old.items() if name.endswith(".data"))  # weights byte for byte
    again = runner.invoke(app, ["add-inpainting", str(bundle)])
    assert again.exit_code != 0 and "already take the committed actions" in again.output


def test_the_shipped_bundle_was_given_inpainting_and_computes_what_it_did():
    manifest = Policy.load(SHIPPED).manifest
    assert manifest.rtc == {"method": "inpainting", "max_delay": manifest.horizon - 1}
    record = manifest.parity["inpainting_added"]
    assert max(record["d0_max_abs_diff"]) == 0.0 and max(record["committed_rows_max_abs_diff"]) == 0.0
