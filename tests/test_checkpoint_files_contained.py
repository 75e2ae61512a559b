"""A LeRobot ``pretrained_model`` folder and an openpi ``assets/`` folder are read only from inside themselves, and
every field read from their JSON is typed: each bad value is one ExportError naming the file, the field, the value and
what was expected. Real folders: copies of the LeRobot pi0.5 fixture in tmp_path."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from export import checkpoint_sources, safetensors_checkpoint
from kinrt_edge.core.errors import ExportError, KinRTError

FIXTURES = Path(__file__).parent / "fixtures" / "openpi"
LEROBOT = FIXTURES / "pi05_dummy_lerobot" / "pretrained_model"
OPENPI = FIXTURES / "pi05_dummy" / "checkpoint" / "100"
VIT_HEADS = json.loads((FIXTURES / "pi05_dummy" / "fixture.json").read_text())["config"]["siglip"]["num_heads"]
STATS = "policy_preprocessor_step_2_normalizer_processor.safetensors"
OUTSIDE_VALUE = 7777.25  # the statistics outside the checkpoint hold this everywhere: it must never reach a result


def lerobot_copy(tmp_path: Path) -> Path:
    folder = tmp_path / "pretrained_model"
    shutil.copytree(LEROBOT, folder)
    return folder


def outside_stats(tmp_path: Path) -> Path:
    """Statistics outside the checkpoint, valid ones: a reader that followed the path would succeed with them."""
    outside = tmp_path / "elsewhere"
    outside.mkdir(exist_ok=True)
    shutil.copy(LEROBOT / STATS, outside / "stats.safetensors")
    return outside / "stats.safetensors"


def edit_json(path: Path, edit) -> None:
    doc = json.loads(path.read_text())
    doc = edit(doc)
    path.write_text(json.dumps(doc))


def with_state_file(value):
    def edit(doc):
        next(s for s in doc["steps"] if s["registry_name"] == "normalizer_processor")["state_file"] = value
        return doc

    return edit


def load(folder: Path):
    return checkpoint_sources.load_source(checkpoint_sources.detect(folder), action_mode="absolute", vit_heads=VIT_HEADS)


def test_the_copied_folder_loads():  # the baseline every refusal below departs from
    ckpt = load(LEROBOT)
    assert ckpt.model.cfg.horizon == 50 and ckpt.extra["source"]["prompt_state_dim"] == 32


# ------------------------------------------------------------------------------------ state_file stays in the folder


@pytest.mark.parametrize("how", ["absolute", "dotdot", "symlink"])
def test_a_state_file_outside_the_folder_is_refused(tmp_path, how):
    folder = lerobot_copy(tmp_path)
    outside = outside_stats(tmp_path)
    if how == "absolute":
        value = str(outside)
    elif how == "dotdot":
        value = "../elsewhere/stats.safetensors"
    else:
        (folder / "link.safetensors").symlink_to(outside)
        value = "link.safetensors"
    edit_json(folder / "policy_preprocessor.json", with_state_file(value))
    with pytest.raises(ExportError) as err:
        load(folder)
    message = str(err.value)
    assert "policy_preprocessor.json" in message and "state_file" in message and repr(value) in message
    assert "inside" in message  # what is expected


def test_a_state_file_that_is_a_device_is_refused(tmp_path):
    folder = lerobot_copy(tmp_path)
    edit_json(folder / "policy_preprocessor.json", with_state_file("/dev/zero"))
    with pytest.raises(ExportError, match=r"policy_preprocessor.json: state_file '/dev/zero' is absolute"):
        load(folder)
    (folder / "zero").symlink_to("/dev/zero")  # the same device reached through a link inside the folder
    edit_json(folder / "policy_preprocessor.json", with_state_file("zero"))
    with pytest.raises(ExportError, match=r"state_file 'zero' leads outside the folder"):
        load(folder)


def test_a_state_file_that_is_a_folder_inside_is_refused(tmp_path):
    folder = lerobot_copy(tmp_path)
    (folder / "sub").mkdir()
    edit_json(folder / "policy_preprocessor.json", with_state_file("sub"))
    with pytest.raises(ExportError, match=r"state_file 'sub' is not a regular file"):
        load(folder)


def test_an_asset_folder_linked_outside_an_openpi_checkpoint_is_refused(tmp_path):
    from export.openpi_checkpoint import read_norm_stats

    step = tmp_path / "100"
    (step / "assets").mkdir(parents=True)
    shutil.copytree(OPENPI / "assets", tmp_path / "elsewhere")  # valid statistics, outside the checkpoint
    asset = next(p.name for p in (tmp_path / "elsewhere").iterdir())
    (step / "assets" / asset).symlink_to(tmp_path / "elsewhere" / asset)
    with pytest.raises(ExportError, match=rf"norm_stats.json '{asset}/norm_stats.json' leads outside the folder"):
        read_norm_stats(step)
    with pytest.raises(ExportError, match=r"'../../elsewhere/norm_stats.json' leads outside the folder"):
        read_norm_stats(step, "../../elsewhere")


# ------------------------------------------------------------------------------------------- config.json is typed


@pytest.mark.parametrize(
    "edit, field, expected",
    [
        (lambda c: [c], "the whole file", "a JSON object"),
        (lambda c: {**c, "chunk_size": "x"}, "chunk_size", "an integer"),
        (lambda c: {**c, "chunk_size": 2.5}, "chunk_size", "an integer"),  # never truncated to a horizon of 2
        (lambda c: {**c, "chunk_size": True}, "chunk_size", "an integer"),
        (lambda c: {**c, "chunk_size": 0}, "chunk_size", "an integer"),
        (lambda c: {**c, "tokenizer_max_length": -3}, "tokenizer_max_length", "an integer"),
        (lambda c: {**c, "max_state_dim": "x"}, "max_state_dim", "an integer"),
        (lambda c: {**c, "normalization_mapping": "x"}, "normalization_mapping", "a JSON object"),
        (lambda c: {**c, "normalization_mapping": {"STATE": ["QUANTILES"], "ACTION": ["QUANTILES"]}}, "normalization_mapping", "alike"),
        (lambda c: {**c, "paligemma_variant": ["dummy"]}, "paligemma_variant", "one of"),
    ],
    ids=["list", "chunk-str", "chunk-2.5", "chunk-bool", "chunk-0", "tokens-neg", "state-dim-str", "norm-str", "norm-list", "variant-list"],
)
def test_a_config_field_of_the_wrong_type_is_one_error(tmp_path, edit, field, expected):
    folder = lerobot_copy(tmp_path)
    edit_json(folder / "config.json", edit)
    with pytest.raises(ExportError) as err:
        load(folder)
    message = str(err.value)
    assert "config.json" in message and field in message and expected in message, message


def test_the_export_command_prints_one_line_not_a_traceback(tmp_path, sp_model):
    from kinrt_edge.cli import app

    folder = lerobot_copy(tmp_path)
    edit_json(folder / "config.json", lambda c: {**c, "chunk_size": 2.5})
    result = CliRunner().invoke(
        app, ["export", str(folder), "-o", str(tmp_path / "b"), "--vit-heads", str(VIT_HEADS), "--tokenizer", str(sp_model)]
    )
    assert result.exit_code == 1 and not isinstance(result.exception, (TypeError, ValueError)), result.output
    assert "chunk_size is 2.5; expected an integer" in " ".join(result.output.split())
    assert not (tmp_path / "b").exists()


# ---------------------------------------------------------------------------------- dtypes: refused, never cast


def test_a_tensor_of_a_dtype_the_model_does_not_have_is_refused(tmp_path):
    from safetensors.numpy import load_file, save_file

    folder = lerobot_copy(tmp_path)
    tensors = load_file(folder / "model.safetensors")
    tensors["model.action_in_proj.bias"] = tensors["model.action_in_proj.bias"].astype(np.int8)
    save_file(tensors, folder / "model.safetensors")
    with pytest.raises(
        ExportError, match=r"model.safetensors: 1 tensors have a dtype the model does not have: model.action_in_proj.bias \(I8\)"
    ):
        safetensors_checkpoint.read_safetensors(folder)


# ------------------------------------------------------------------------------------------------------- fuzzing

JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats(allow_nan=True) | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=6,
)
PATHS = st.sampled_from(
    ["../elsewhere/stats.safetensors", "/dev/zero", "link", "sub", "", ".", "..", "a\0b", "x" * 300, STATS, "./" + STATS]
)
CONFIG_FIELDS = [
    "type",
    "chunk_size",
    "action_horizon",
    "max_state_dim",
    "tokenizer_max_length",
    "normalization_mapping",
    "paligemma_variant",
    "action_expert_variant",
]
OWN_STATS = safetensors_checkpoint.read_norm_stats(safetensors_checkpoint.read_safetensors(LEROBOT)[1])[1:]


@pytest.fixture(scope="module")
def fuzz_folder(tmp_path_factory):
    """One copy, edited in place per example (copying 2.6 MB fifty times would be the whole budget)."""
    from safetensors.numpy import load_file, save_file

    tmp = tmp_path_factory.mktemp("fuzz")
    folder = lerobot_copy(tmp)
    outside = tmp / "elsewhere"
    outside.mkdir()
    tensors = load_file(LEROBOT / STATS)  # valid statistics of a value no real folder holds: reading them would pass
    save_file({k: np.full_like(v, OUTSIDE_VALUE) for k, v in tensors.items()}, outside / "stats.safetensors")
    (folder / "link").symlink_to(outside / "stats.safetensors")
    (folder / "sub").mkdir()
    return folder


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    config_edits=st.dictionaries(st.sampled_from(CONFIG_FIELDS), JSON, max_size=3),
    state_file=PATHS | JSON,
    steps=st.sampled_from(["keep", "not a list", "list of junk", "no normalizer"]),
)
def test_fuzzed_checkpoint_json_gives_only_project_errors_and_never_reads_outside(fuzz_folder, config_edits, state_file, steps):
    folder = fuzz_folder
    config = json.loads((LEROBOT / "config.json").read_text())
    pipeline = json.loads((LEROBOT / "policy_preprocessor.json").read_text())
    with_state_file(state_file)(pipeline)
    if steps == "not a list":
        pipeline["steps"] = "x"
    elif steps == "list of junk":
        pipeline["steps"] = [1, None, "normalizer_processor"]
    elif steps == "no normalizer":
        pipeline["steps"] = [s for s in pipeline["steps"] if s["registry_name"] != "normalizer_processor"]
    (folder / "config.json").write_text(json.dumps({**config, **config_edits}))
    (folder / "policy_preprocessor.json").write_text(json.dumps(pipeline))
    try:
        tensors, layout = safetensors_checkpoint.read_safetensors(folder)  # the model itself is the fixture's: skip mapping
        safetensors_checkpoint.infer_config(tensors, layout, vit_heads=VIT_HEADS)
        _, state, actions = safetensors_checkpoint.read_norm_stats(layout)
    except KinRTError:
        return
    # it loaded: then the statistics are the folder's own, never the outside file's
    assert not np.any(state.q01 == OUTSIDE_VALUE) and not np.any(actions.q99 == OUTSIDE_VALUE)
    assert np.array_equal(state.q01, OWN_STATS[0].q01) and np.array_equal(actions.q99, OWN_STATS[1].q99)
