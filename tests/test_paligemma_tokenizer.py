"""The PaliGemma SentencePiece tokenizer, against the real sentencepiece library and a model trained here (the real
paligemma_tokenizer.model cannot be downloaded): openpi's pi0.5 and pi0 prompt layouts, token for token."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import sentencepiece
from typer.testing import CliRunner

from kinrt_edge.cli import app
from kinrt_edge.core import tasks
from kinrt_edge.core.errors import BundleError, ObservationError
from kinrt_edge.core.manifest import MANIFEST_NAME
from kinrt_edge.core.manifest_schema import validate
from kinrt_edge.core.paligemma_tokenizer import PaliGemmaTokenizer, state_bins
from kinrt_edge.runtime.bundle import load_bundle
from kinrt_edge.runtime.policy import Policy

VOCAB = 400  # byte fallback takes 256 + 4 special pieces; the tiny preset's embedding table holds more than this


@pytest.fixture(scope="session")
def sp(sp_model):
    """sentencepiece itself, loaded on its own: what the tokenizer's output is compared with."""
    return sentencepiece.SentencePieceProcessor(model_file=str(sp_model))


@pytest.fixture(scope="session")
def pi05(sp_model):
    return PaliGemmaTokenizer.load(sp_model, "pi05")


@pytest.fixture(scope="session")
def pi0(sp_model):
    return PaliGemmaTokenizer.load(sp_model, "pi0")


def ids_of(tokens, mask):
    assert mask[: mask.sum()].all() and not mask[mask.sum() :].any()  # valid tokens first, then padding
    return tokens[mask].tolist()


def test_pi05_layout_is_openpis(pi05, sp):
    tokens, mask = pi05.tokenize("Pick up the box", 200, np.array([-1.0, 0.0, 1.0], np.float32))
    ids = ids_of(tokens, mask)
    expected = "Task: Pick up the box, State: 0 128 255;\nAction: "
    assert ids[0] == sp.bos_id() and ids.count(sp.bos_id()) == 1
    assert sp.decode(ids) == expected
    assert ids == sp.encode(expected, add_bos=True)


def test_state_bins_are_numpys_digitize_unclipped():
    """digitize(state, linspace(-1, 1, 257)[:-1]) - 1, not clipped (openpi's): above 1 is 255, below -1 is -1."""
    state = np.array([-1.0, -0.5, 0.0, 0.5, 0.999, 1.0, 1.5, -1.0001, -3.0])
    assert state_bins(state).tolist() == [0, 64, 128, 192, 255, 255, 255, -1, -1]
    x = np.random.default_rng(0).uniform(-1.2, 1.2, 1000).astype(np.float32)
    assert np.array_equal(state_bins(x), np.digitize(x, np.linspace(-1, 1, 257)[:-1]) - 1)


def test_out_of_range_state_is_written_as_openpi_does(pi05, sp):
    tokens, mask = pi05.tokenize("press the button", 64, np.array([1.7, -1.2], np.float32))
    assert sp.decode(ids_of(tokens, mask)) == "Task: press the button, State: 255 -1;\nAction: "


def test_padding_and_mask(pi05):
    tokens, mask = pi05.tokenize("pick up the box", 120, np.zeros(14, np.float32))
    n = int(mask.sum())
    assert tokens.shape == mask.shape == (120,) and tokens.dtype == np.int64 and mask.dtype == bool
    assert 0 < n < 120 and mask[:n].all() and not mask[n:].any() and (tokens[n:] == 0).all()


def test_pi0_is_prompt_with_bos_then_newline(pi0, sp):
    tokens, mask = pi0.tokenize("pick_up the box\n", 48)
    ids = ids_of(tokens, mask)
    assert ids == sp.encode("pick up the box", add_bos=True) + sp.encode("\n")
    assert ids[-len(sp.encode("\n")) :] == sp.encode("\n")


def test_cleaning_without_lowercasing(pi05, sp):
    state = np.zeros(2, np.float32)
    messy = pi05.tokenize("  Pick_up the\nBox \n", 80, state)
    clean = pi05.tokenize("Pick up the Box", 80, state)
    assert np.array_equal(messy[0], clean[0]) and np.array_equal(messy[1], clean[1])
    lower = pi05.tokenize("pick up the box", 80, state)
    assert not np.array_equal(clean[0], lower[0])
    assert sp.decode(ids_of(*clean)).startswith("Task: Pick up the Box, State: ")


def test_too_long_prompt_is_one_clear_error(pi05):
    with pytest.raises(ObservationError, match=r"needs \d+ tokens but the model takes at most 20"):
        pi05.tokenize(tasks.PROMPTS["handover_pen"], 20, np.zeros(14, np.float32))


def test_length_is_the_longest_state(pi05):
    """`length` (what the robot and the sim check before they start) never undercounts any state."""
    prompt = tasks.PROMPTS["pick_box"]
    bound = pi05.length(prompt, 14)
    rng = np.random.default_rng(0)
    for state in [np.zeros(14), np.full(14, 0.999), np.full(14, -1.5), *rng.uniform(-1.3, 1.3, (200, 14))]:
        assert pi05.tokenize(prompt, 400, state.astype(np.float32))[1].sum() <= bound
    assert pi05.tokenize(prompt, bound, np.full(14, 0.999, np.float32))  # the real limit fits a normal prompt
    assert bound <= 200  # openpi's pi0.5 max_len takes every DIYRobot prompt with a 14-joint state


def test_state_must_match_the_format(pi05, pi0):
    with pytest.raises(ObservationError, match="pi05 prompt format needs state"):
        pi05.tokenize("pick up the box", 64)
    with pytest.raises(ObservationError, match="pi0 prompt format takes no state"):
        pi0.tokenize("pick up the box", 64, np.zeros(14, np.float32))


def test_spec_and_vocab(pi05, sp_model, sp):
    spec = pi05.spec()
    assert spec["type"] == "sentencepiece" and spec["format"] == "pi05" and spec["file"] == "paligemma_tokenizer.model"
    assert spec["vocab_size"] == sp.get_piece_size() == VOCAB
    assert PaliGemmaTokenizer.from_spec(spec, sp_model.parent) == pi05


def test_load_errors(tmp_path, sp_model):
    with pytest.raises(BundleError, match="missing"):
        PaliGemmaTokenizer.load(tmp_path / "nope.model", "pi05")
    (tmp_path / "bad.model").write_bytes(b"not a sentencepiece model")
    with pytest.raises(BundleError, match="not a SentencePiece model"):
        PaliGemmaTokenizer.load(tmp_path / "bad.model", "pi05")
    with pytest.raises(BundleError, match="unknown prompt format 'pi1'"):
        PaliGemmaTokenizer.load(sp_model, "pi1")
    with pytest.raises(BundleError, match="sha256 does not match"):
        PaliGemmaTokenizer.load(sp_model, "pi05", sha256="0" * 64)


# ---------------------------------------------------------------------------------------------- in a bundle


@pytest.fixture(scope="session")
def sp_checkpoint(tmp_path_factory, sp_model):
    """A tiny checkpoint with openpi's 200 prompt tokens, the SentencePiece model next to it (as openpi users keep it)."""
    from export.checkpoint import random_checkpoint, save_checkpoint

    folder = tmp_path_factory.mktemp("sp_ckpt")
    save_checkpoint(random_checkpoint("tiny", 0, max_tokens=200), folder / "ckpt.pt")
    shutil.copyfile(sp_model, folder / "paligemma_tokenizer.model")
    return folder / "ckpt.pt"


@pytest.fixture(scope="session")
def sp_export(sp_checkpoint, tmp_path_factory):
    """`kinrt-edge export` finding the tokenizer beside the checkpoint (read-only: copy it before tampering)."""
    out = tmp_path_factory.mktemp("sp_bundle") / "bundle"
    result = CliRunner().invoke(app, ["export", str(sp_checkpoint), "-o", str(out)])
    assert result.exit_code == 0, result.output
    return out, result.output


@pytest.fixture(scope="session")
def sp_bundle(sp_export):
    return sp_export[0]


@pytest.fixture
def bundle_copy(sp_bundle, tmp_path):
    shutil.copytree(sp_bundle, tmp_path / "bundle")
    return tmp_path / "bundle"


def test_export_uses_the_tokenizer_beside_the_checkpoint_and_says_so(sp_export, sp_model):
    bundle, output = sp_export
    assert "found next to the checkpoint" in output
    data = json.loads((bundle / MANIFEST_NAME).read_text())
    sha = hashlib.sha256(sp_model.read_bytes()).hexdigest()
    assert data["tokenizer"] == {
        "type": "sentencepiece",
        "file": "paligemma_tokenizer.model",
        "format": "pi05",
        "vocab_size": VOCAB,
        "sha256": sha,
    }
    assert data["files"]["paligemma_tokenizer.model"]["sha256"] == sha
    assert (bundle / "paligemma_tokenizer.model").read_bytes() == sp_model.read_bytes()
    validate(data)


def test_check_command_passes(sp_bundle):
    result = CliRunner().invoke(app, ["check", str(sp_bundle)])
    assert result.exit_code == 0, result.output


def test_runtime_tokens_are_sentencepieces(sp_bundle, sp):
    policy = Policy.load(sp_bundle)
    m = policy.manifest
    state = m.state_stats.unnormalize(np.linspace(-1.1, 1.1, 14), m.config.norm_mode)
    images = {"base_0_rgb": np.full((48, 64, 3), 128, np.uint8)}
    feed = policy.transform.prefix_inputs(images, tasks.PROMPTS["pick_box"], state)
    normalized = m.state_stats.normalize(state, m.config.norm_mode)
    bins = " ".join(str(b) for b in np.digitize(normalized, np.linspace(-1, 1, 257)[:-1]) - 1)
    expected = sp.encode(f"Task: {tasks.PROMPTS['pick_box']}, State: {bins};\nAction: ", add_bos=True)
    assert feed["tokens"][feed["token_mask"]].tolist() == expected
    assert feed["tokens"].shape == (200,) and not feed["token_mask"][len(expected) :].any()
    out = policy.infer(images, tasks.PROMPTS["pick_box"], state, seed=0)
    assert np.isfinite(out.actions).all()


def test_parity_samples_are_tokenized_by_sentencepiece(sp_checkpoint, sp_model, sp):
    """The export's parity check feeds both sides the bundle's own tokens."""
    from export import tokenizer_file
    from export.checkpoint import load_checkpoint
    from export.parity import TASK_WORDS, parity_samples

    ckpt = load_checkpoint(sp_checkpoint)
    ckpt = dataclasses.replace(ckpt, tokenizer=tokenizer_file.load_for_model(sp_model, ckpt.config))
    for i, sample in enumerate(parity_samples(ckpt, 2, seed=0)):
        ids = sample.graph_inputs["tokens"][sample.graph_inputs["token_mask"]].tolist()
        assert ids[0] == sp.bos_id() and sp.decode(ids).startswith(f"Task: {TASK_WORDS[i]}, State: ")


def test_robot_checks_the_prompt_fits(sp_bundle):
    from kinrt_edge.core.errors import ConfigError
    from kinrt_edge.robot.run import check_prompt_fits

    policy = Policy.load(sp_bundle)
    for prompt in tasks.PROMPTS.values():  # every DIYRobot instruction fits openpi's 200 tokens
        check_prompt_fits(prompt, policy)
    with pytest.raises(ConfigError, match="does not fit the policy"):
        check_prompt_fits("pick up the box " * 40, policy)


@pytest.mark.parametrize("damage", ["flip", "delete"])
def test_damaged_tokenizer_file_is_refused(bundle_copy, damage):
    path = bundle_copy / "paligemma_tokenizer.model"
    if damage == "flip":
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))
    else:
        path.unlink()
    with pytest.raises(BundleError, match="paligemma_tokenizer.model.*" + ("sha256" if damage == "flip" else "missing")):
        load_bundle(bundle_copy)


def _edit_manifest(bundle, edit):
    path = bundle / MANIFEST_NAME
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["tokenizer"].update(type="wordpiece"), "unknown tokenizer type 'wordpiece'"),
        (lambda d: d["tokenizer"].update(format="pi1"), "tokenizer format 'pi1' is unknown"),
        (lambda d: d["tokenizer"].pop("sha256"), "tokenizer spec lacks 'sha256'"),
        (lambda d: d["tokenizer"].update(file="../paligemma_tokenizer.model"), "not a plain file name"),
        (lambda d: d["config"].update(vocab_size=300), "has 400 pieces, more than config.vocab_size 300"),
        (lambda d: d["tokenizer"].update(format="pi0"), "format 'pi0' does not fit config.state_mode 'tokens'"),
        (lambda d: d["files"].pop("paligemma_tokenizer.model"), "paligemma_tokenizer.model is not listed"),
    ],
)
def test_manifest_reader_refuses(bundle_copy, edit, message):
    _edit_manifest(bundle_copy, edit)
    with pytest.raises(BundleError, match=re.escape(message)):
        load_bundle(bundle_copy)


def test_export_refuses_what_the_model_cannot_take(sp_model):
    from export import tokenizer_file
    from kinrt_edge.core.config import preset
    from kinrt_edge.core.errors import ExportError

    with pytest.raises(ExportError, match=r"400 pieces but the model's embedding table holds 300"):
        tokenizer_file.load_for_model(sp_model, preset("tiny", max_tokens=200, vocab_size=300))
    with pytest.raises(ExportError, match=r"takes 64 prompt tokens .* needs \d+ before any task text"):
        tokenizer_file.load_for_model(sp_model, preset("tiny", max_tokens=64))
    with pytest.raises(ExportError, match="--prompt-format pi0 does not fit"):
        tokenizer_file.load_for_model(sp_model, preset("tiny", max_tokens=200), "pi0")


def test_export_options_refuse_a_bad_tokenizer(sp_checkpoint, tmp_path):
    (tmp_path / "bad.model").write_text("not a model")
    runs = {
        "--prompt-format pi0 does not fit": [
            "--tokenizer",
            str(sp_checkpoint.parent / "paligemma_tokenizer.model"),
            "--prompt-format",
            "pi0",
        ],
        "not a SentencePiece model": ["--tokenizer", str(tmp_path / "bad.model")],
    }
    for message, options in runs.items():
        result = CliRunner().invoke(app, ["export", str(sp_checkpoint), "-o", str(tmp_path / "out"), *options])
        assert result.exit_code == 1 and message in result.output, result.output
        assert not (tmp_path / "out").exists()


def test_quantized_variant_carries_the_tokenizer(sp_bundle, tmp_path):
    from export.quantize import quantize_bundle

    manifest = quantize_bundle(sp_bundle, tmp_path / "int8", method="int8-weights", fidelity_samples=2)
    assert manifest.tokenizer == load_bundle(sp_bundle).tokenizer
    assert Policy.load(tmp_path / "int8").transform.tokenizer.file == "paligemma_tokenizer.model"


def test_edge_runs_the_bundle_without_torch(sp_bundle):
    script = textwrap.dedent(f"""
        import sys
        sys.modules["torch"] = None  # any `import torch` now raises ImportError
        import numpy as np
        from kinrt_edge.cli import app
        from kinrt_edge.runtime.policy import Policy
        policy = Policy.load({str(sp_bundle)!r})
        out = policy.infer({{"base_0_rgb": np.full((48, 64, 3), 128, np.uint8)}}, "press button", np.zeros(14, np.float32), seed=0)
        assert np.isfinite(out.actions).all()
        try:
            app(["check", {str(sp_bundle)!r}])
        except SystemExit as e:
            assert not e.code, e.code
        print("ran without torch", type(policy.transform.tokenizer).__name__)
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "ran without torch PaliGemmaTokenizer" in result.stdout


def test_checkpoint_tokenizer_option_keeps_the_word_tokenizer(sp_checkpoint, tmp_path):
    """A tokenizer model beside the checkpoint is not forced on it: --checkpoint-tokenizer keeps the checkpoint's own."""
    out = tmp_path / "words"
    options = ["--steps", "1", "--parity-samples", "1"]
    result = CliRunner().invoke(app, ["export", str(sp_checkpoint), "-o", str(out), "--checkpoint-tokenizer", *options])
    assert result.exit_code == 0 and "found next to the checkpoint" not in result.output, result.output
    data = json.loads((out / MANIFEST_NAME).read_text())
    assert data["tokenizer"]["type"] == "words+bytes+state-bins" and "paligemma_tokenizer.model" not in data["files"]
    both = ["--tokenizer", str(sp_checkpoint.parent / "paligemma_tokenizer.model"), "--checkpoint-tokenizer"]
    result = CliRunner().invoke(app, ["export", str(sp_checkpoint), "-o", str(tmp_path / "both"), *both])
    assert result.exit_code != 0 and "exclude each other" in result.output, result.output
