"""experts.onnx: every expert in one graph, picked by an `expert` input: what each expert graph computes, written by
the export and by `kinrt-edge merge-experts`, run by the runtime as its one expert session."""

from __future__ import annotations

import json
import shutil

import numpy as np
import onnx
import pytest
from typer.testing import CliRunner

from export.checkpoint import random_checkpoint, save_checkpoint
from export.exporter import export_bundle
from export.merged_experts import MERGED_FILE, merge_into_bundle
from kinrt_edge.cli import app
from kinrt_edge.core.errors import BundleError, ExportError, ObservationError
from kinrt_edge.core.graph_io import CACHE_INPUTS, PREFIX_OUTPUTS, expert_feed
from kinrt_edge.core.manifest import MANIFEST_NAME, read_manifest
from kinrt_edge.core.manifest_schema import validate
from kinrt_edge.runtime.bundle import load_bundle
from kinrt_edge.runtime.policy import Policy, expert_threads


@pytest.fixture(scope="module")
def rtc_bundle(tmp_path_factory):
    """A 4-expert model trained-for-RTC (prefix-conditioned graphs: the committed path runs inside the branches)."""
    folder = tmp_path_factory.mktemp("merged")
    save_checkpoint(random_checkpoint("tiny", seed=4, rtc_max_delay=5), folder / "ckpt.pt")
    export_bundle(folder / "ckpt.pt", folder / "bundle", steps=3, parity_count=1)
    return folder / "bundle"


def _feed(policy: Policy, delay: int) -> dict:
    m, rng = policy.manifest, np.random.default_rng(delay)
    images = {c: rng.integers(0, 256, (m.image_size, m.image_size, 3), dtype=np.uint8) for c in m.camera_names}
    state = policy.state_stats.mean.astype(np.float32)
    out = dict(zip(PREFIX_OUTPUTS, policy.prefix.run(list(PREFIX_OUTPUTS), policy.prefix_inputs(images, "pick box", state))))
    noise = rng.standard_normal((m.horizon, m.action_dim)).astype(np.float32)
    committed = rng.uniform(-1, 1, noise.shape).astype(np.float32)
    return expert_feed(noise, *(out[n] for n in CACHE_INPUTS), committed, delay)


def test_the_export_writes_a_merged_graph_the_runtime_runs_for_every_expert(rtc_bundle):
    m = load_bundle(rtc_bundle)  # verify=True: experts.onnx is listed and hashed
    assert m.merged_experts.file == MERGED_FILE and m.merged_experts.inputs[-1].name == "expert"
    assert m.parity["merged_experts_max_abs_diff"] <= 1e-5
    validate(json.loads((rtc_bundle / MANIFEST_NAME).read_text()))  # the schema's Draft 2020-12 validator
    merged, separate = Policy.load(rtc_bundle), Policy.load(rtc_bundle, merged=False)
    assert merged.merged is not None and merged.experts == [None] * 4 and merged.loaded_experts == [0, 1, 2, 3]
    assert separate.merged is None and all(s is not None for s in separate.experts)
    for delay in (0, 5):
        feed = _feed(separate, delay)
        chunks = [merged.run_expert(k, feed) for k in range(4)]
        for k, chunk in enumerate(chunks):
            assert np.abs(chunk - separate.run_expert(k, feed)).max() <= 1e-5, (k, delay)
            np.testing.assert_allclose(chunk[:delay], feed["action_prefix"][:delay], atol=1e-5)  # committed, as given
        assert min(np.abs(c - chunks[0]).max() for c in chunks[1:]) > 1e-3  # the index does pick another expert
    with pytest.raises(ObservationError, match="expert 4 does not exist; this bundle has 4 expert graphs"):
        merged.run_expert(4, feed)  # the If chain alone would hand back its placeholder


def test_a_subset_of_experts_runs_one_session_per_expert_graph(rtc_bundle):
    policy = Policy.load(rtc_bundle, experts=[2])
    assert policy.merged is None and policy.loaded_experts == [2]
    rng = np.random.default_rng(0)
    images = {c: rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for c in policy.manifest.camera_names}
    state = policy.state_stats.mean.astype(np.float32)
    assert policy.infer(images, "pick box", state, seed=0, expert=2).expert == 2


def test_merge_experts_adds_the_graph_to_a_bundle_without_it(tiny_checkpoint, tmp_path):
    bundle = tmp_path / "b"
    result = CliRunner().invoke(app, ["export", str(tiny_checkpoint), "-o", str(bundle), "--steps", "2", "--no-merged-experts"])
    assert result.exit_code == 0, result.output
    before = load_bundle(bundle)
    assert before.merged_experts is None and not (bundle / MERGED_FILE).exists()
    assert Policy.load(bundle).merged is None  # such a bundle still runs, one session per expert
    result = CliRunner().invoke(app, ["merge-experts", str(bundle)])
    assert result.exit_code == 0, result.output
    assert "4 experts in one graph" in result.output
    after = load_bundle(bundle)
    assert after.merged_experts is not None
    assert {n: e for n, e in after.files.items() if n != MERGED_FILE} == before.files  # every other file as it was
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folder left
    assert Policy.load(bundle).merged is not None


def test_a_dense_bundle_has_nothing_to_merge(tmp_path):
    save_checkpoint(random_checkpoint("tiny", seed=0, num_experts=0), tmp_path / "dense.pt")
    m = export_bundle(tmp_path / "dense.pt", tmp_path / "dense", steps=2, parity_count=1)
    assert m.merged_experts is None and not (tmp_path / "dense" / MERGED_FILE).exists()
    with pytest.raises(ExportError, match="has one expert graph \\(a dense model\\): there is nothing to merge"):
        merge_into_bundle(tmp_path / "dense")


def test_a_merged_graph_entry_that_does_not_fit_the_config_is_refused(tiny_bundle, tmp_path):
    bundle = tmp_path / "b"
    shutil.copytree(tiny_bundle, bundle)
    data = json.loads((bundle / MANIFEST_NAME).read_text())
    data["graphs"]["merged_experts"]["inputs"].pop()  # no `expert` input
    (bundle / MANIFEST_NAME).write_text(json.dumps(data))
    with pytest.raises(BundleError, match=r"graphs experts.onnx inputs .* the config implies .*expert\[\]:int64"):
        read_manifest(bundle)


def test_the_merged_graph_holds_each_expert_once_and_the_shared_weights_once(tiny_bundle):
    m = load_bundle(tiny_bundle)
    merged = onnx.load(str(m.path(MERGED_FILE)), load_external_data=False).graph
    single = onnx.load(str(m.path(m.experts[0].file)), load_external_data=False).graph
    locations = lambda g: [e.value for t in g.initializer for e in t.external_data if e.key == "location"]  # noqa: E731
    mine = [loc for loc in locations(single) if loc == "expert_0.data"]
    assert mine and all(locations(merged).count(f"expert_{k}.data") == len(mine) for k in range(4))
    assert locations(merged).count("experts_shared.data") == locations(single).count("experts_shared.data")
    assert sum(n.op_type == "If" for n in merged.node) == 4  # a flat chain, one branch per expert
    assert all(len(t.raw_data) < 1024 for t in merged.initializer)  # no weights of its own: it reads the data files


def test_a_dispatch_bound_expert_graph_runs_on_one_thread_and_a_wide_one_on_the_prefix_threads(rtc_bundle):
    assert expert_threads(64, 2) == 1 and expert_threads(1024, 2) == 2 and expert_threads(1024, None) is None
    policy, separate = Policy.load(rtc_bundle, threads=2), Policy.load(rtc_bundle, threads=2, merged=False)
    assert policy.manifest.config.expert_width <= 256  # the tiny preset: dispatch-bound, as the demo is
    assert policy.prefix.get_session_options().intra_op_num_threads == 2
    assert policy.merged.get_session_options().intra_op_num_threads == 1
    assert all(s.get_session_options().intra_op_num_threads == 1 for s in separate.experts)
