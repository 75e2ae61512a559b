"""Export hardening: `-o` replaces only a bundle or an empty folder; NaN, inf and unexpected dtypes never pass."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from export.checkpoint import load_checkpoint, random_checkpoint, save_checkpoint
from export.exporter import export_bundle
from export.quantize import quantize_bundle
from kinrt_edge.bench import fidelity
from kinrt_edge.bench.observations import observation
from kinrt_edge.cli import app
from kinrt_edge.core.errors import BundleError, CheckpointError, ExportError
from kinrt_edge.core.manifest import read_manifest, write_manifest
from kinrt_edge.core.transforms import NormStats
from kinrt_edge.runtime.policy import Policy

FAST = ["--steps", "1", "--parity-samples", "1"]


def export(ckpt, out, *extra):
    result = CliRunner().invoke(app, ["export", str(ckpt), "-o", str(out), *FAST, *extra])
    result.text = " ".join(result.output.split())  # rich wraps long lines
    return result


def staging(target):
    """Hidden folders of an export beside its target (.<name>.tmp-*, .old-*, .fp32-*, .work-*)."""
    return sorted(p.name for p in target.parent.iterdir() if p.name.startswith(f".{target.name}."))


def edited_checkpoint(tmp_path, edit):
    """A tiny checkpoint file whose payload dict `edit` changed (as torch.load(weights_only=True) reads it)."""
    path = tmp_path / "edited.pt"
    save_checkpoint(random_checkpoint("tiny", 0), path)
    payload = torch.load(path, weights_only=True)
    edit(payload)
    torch.save(payload, path)
    return path


# ------------------------------------------------------------------------------------------ what `-o` may replace


@pytest.mark.parametrize("force", [[], ["--force"]])
def test_folder_with_a_user_file_is_refused_and_kept(tiny_checkpoint, tmp_path, force):
    out = tmp_path / "home"
    out.mkdir()
    (out / "thesis.txt").write_text("years of work")
    result = export(tiny_checkpoint, out, *force)
    assert result.exit_code == 1, result.output
    assert "not a kinrt bundle" in result.text and "thesis.txt" in result.text
    assert (out / "thesis.txt").read_text() == "years of work" and sorted(out.iterdir()) == [out / "thesis.txt"]
    assert staging(out) == []


def test_file_target_is_refused_and_untouched(tiny_checkpoint, tmp_path):
    out = tmp_path / "bundle"
    out.write_bytes(b"not a folder")
    result = export(tiny_checkpoint, out, "--force")
    assert result.exit_code == 1, result.output
    assert "is a file" in result.text
    assert out.read_bytes() == b"not a folder" and staging(out) == []


def test_symlink_target_is_refused(tiny_checkpoint, tiny_bundle, tmp_path):
    real = tmp_path / "real"
    shutil.copytree(tiny_bundle, real)
    link = tmp_path / "link"
    link.symlink_to(real)
    result = export(tiny_checkpoint, link, "--force")
    assert result.exit_code == 1, result.output
    assert "symbolic link" in result.text
    assert link.is_symlink() and read_manifest(real).steps == read_manifest(tiny_bundle).steps


def test_bundle_holding_a_user_file_is_refused(tiny_checkpoint, tiny_bundle, tmp_path):
    out = tmp_path / "b"
    shutil.copytree(tiny_bundle, out)
    (out / "notes.txt").write_text("mine")
    result = export(tiny_checkpoint, out, "--force")
    assert result.exit_code == 1, result.output
    assert "notes.txt" in result.text
    assert (out / "notes.txt").read_text() == "mine"


def test_existing_bundle_is_replaced_only_with_force(tiny_checkpoint, tiny_bundle, tmp_path):
    out = tmp_path / "b"
    shutil.copytree(tiny_bundle, out)
    refused = export(tiny_checkpoint, out)
    assert refused.exit_code == 1 and "--force" in refused.text
    result = export(tiny_checkpoint, out, "--force")
    assert result.exit_code == 0, result.output
    assert read_manifest(out).steps == 1 and staging(out) == []


def test_empty_folder_is_accepted_and_stale_staging_is_removed(tiny_checkpoint, tmp_path):
    out = tmp_path / "b"
    out.mkdir()
    for kind in ("tmp", "old", "fp32", "work"):  # left by earlier exports that were killed
        stale = tmp_path / f".b.{kind}-x1y2"
        stale.mkdir()
        (stale / "prefix.data").write_bytes(b"\0" * 64)
    other = tmp_path / ".c.tmp-x1y2"  # another target's: not ours to remove
    other.mkdir()
    result = export(tiny_checkpoint, out)  # no --force: an empty folder holds nothing to lose
    assert result.exit_code == 0, result.output
    assert read_manifest(out).steps == 1
    assert staging(out) == [] and other.is_dir()


def test_int8_export_obeys_the_same_rules(tiny_checkpoint, tiny_bundle, tmp_path):
    user = tmp_path / "user"
    user.mkdir()
    (user / "keep.txt").write_text("mine")
    a_file = tmp_path / "file"
    a_file.write_text("mine")
    for target, what in ((user, "not a kinrt bundle"), (a_file, "is a file")):
        with pytest.raises(ExportError, match=what):
            quantize_bundle(tiny_bundle, target, force=True)
        result = export(tiny_checkpoint, target, "--force", "--quantize", "int8")
        assert result.exit_code == 1 and what in result.text, result.output
    assert (user / "keep.txt").read_text() == "mine" and a_file.read_text() == "mine"
    assert staging(user) == [] and staging(a_file) == []


# ------------------------------------------------------------------------------------------ NaN, inf, dtypes


def test_nan_weights_are_refused_at_load_naming_a_tensor(tmp_path):
    ckpt = random_checkpoint("tiny", 0)
    with torch.no_grad():
        for p in ckpt.model.parameters():
            p.fill_(float("nan"))
    path = tmp_path / "nan.pt"
    save_checkpoint(ckpt, path)
    with pytest.raises(CheckpointError, match=r"'vision\.positions'.*NaN"):
        load_checkpoint(path)
    result = export(path, tmp_path / "b")
    assert result.exit_code == 1 and "vision.positions" in result.text, result.output
    assert not (tmp_path / "b").exists() and staging(tmp_path / "b") == []


def test_nan_weight_in_a_checkpoint_object_is_refused_by_export(tmp_path):
    ckpt = random_checkpoint("tiny", 0)
    with torch.no_grad():
        ckpt.model.vision.patch.bias[3] = float("inf")
    with pytest.raises(ExportError, match=r"vision\.patch\.bias"):
        export_bundle(ckpt, tmp_path / "b", steps=1, parity_count=1)
    assert not (tmp_path / "b").exists()


def test_nan_norm_stats_are_refused(tiny_bundle, tmp_path):
    def nan_mean(payload):
        payload["norm_stats"]["state"]["mean"][2] = float("nan")

    with pytest.raises(CheckpointError, match=r"norm_stats\.state.*mean"):
        load_checkpoint(edited_checkpoint(tmp_path, nan_mean))
    ckpt = random_checkpoint("tiny", 0)
    bad = NormStats(*(np.full_like(getattr(ckpt.action_stats, k), np.nan) for k in NormStats.FIELDS))
    with pytest.raises(ExportError, match=r"norm_stats\.actions"):
        export_bundle(dataclasses.replace(ckpt, action_stats=bad), tmp_path / "b", steps=1, parity_count=1)
    assert not (tmp_path / "b").exists()
    # and the manifest writer, the last line of defence, never writes NaN as a literal
    copy = tmp_path / "copy"
    shutil.copytree(tiny_bundle, copy)
    with pytest.raises(BundleError, match="NaN"):
        write_manifest(copy, dataclasses.replace(read_manifest(copy), action_stats=bad))
    assert "NaN" not in (copy / "manifest.json").read_text()


@pytest.mark.parametrize("dtype", [torch.int64, torch.float64, torch.float16])
def test_unexpected_weight_dtype_is_refused_not_cast(tmp_path, dtype):
    def retype(payload):
        payload["state_dict"]["vision.patch.bias"] = payload["state_dict"]["vision.patch.bias"].to(dtype)

    with pytest.raises(CheckpointError, match=rf"'vision\.patch\.bias'.*{str(dtype).removeprefix('torch.')}"):
        load_checkpoint(edited_checkpoint(tmp_path, retype))


def test_wrong_weight_shape_is_one_clear_error(tmp_path):
    def reshape(payload):
        payload["state_dict"]["vision.patch.bias"] = torch.zeros(7)

    with pytest.raises(CheckpointError, match=r"'vision\.patch\.bias'.*\(7,\)"):
        load_checkpoint(edited_checkpoint(tmp_path, reshape))


def test_graphs_that_output_nan_fail_parity_naming_the_output(tmp_path):
    ckpt = random_checkpoint("tiny", 0)
    with torch.no_grad():  # finite, so the weight check passes, but every patch embedding overflows float32
        ckpt.model.vision.patch.weight.fill_(3e38)
    out = tmp_path / "b"
    with pytest.raises(ExportError, match="parity failed.*prefix_k"):
        export_bundle(ckpt, out, steps=1, parity_count=1)
    assert not out.exists() and staging(out) == []


def test_fidelity_reports_nan_not_zero(tiny_bundle):
    policy = Policy.load(tiny_bundle)
    obs = lambda i: observation(i, policy.manifest.camera_names, policy.state_stats, base_seed=1)
    o = obs(0)
    ref = policy.infer(o.images, o.prompt, o.state, seed=o.seed)
    nan_actions = dataclasses.replace(ref, actions=np.full_like(ref.actions, np.nan), normalized_actions=np.full_like(ref.actions, np.nan))
    figures = fidelity.compare(policy, [nan_actions, ref], [ref, ref], obs, policy.action_stats)
    assert np.isnan(figures["max_abs_err"]) and np.isnan(figures["max_abs_err_pct_range"])
    nan_router = dataclasses.replace(ref, router_probs=np.full_like(ref.router_probs, np.nan))
    figures = fidelity.compare(policy, [nan_router], [ref], obs, policy.action_stats)
    assert figures["router_agreement"] == 0.0  # argmax of NaN is 0 on both sides: that is not agreement
