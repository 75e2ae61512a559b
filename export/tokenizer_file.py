"""The SentencePiece tokenizer of an export: chosen (`--tokenizer`, or the file beside the checkpoint), checked against the
model, and copied into the bundle. Without one, a checkpoint keeps its own word-level tokenizer (this repo's models)."""

from __future__ import annotations

import hashlib
from pathlib import Path

from kinrt_edge.core.config import KinRTConfig
from kinrt_edge.core.errors import ExportError, KinRTError
from kinrt_edge.core.fsio import atomic_write
from kinrt_edge.core.paligemma_tokenizer import PaliGemmaTokenizer

# Names a PaliGemma tokenizer goes by beside a checkpoint (openpi's first).
BESIDE_NAMES = ("paligemma_tokenizer.model", "tokenizer.model")


def beside_checkpoint(checkpoint: str | Path) -> Path | None:
    """A tokenizer model next to the checkpoint file (or inside a checkpoint folder), or None."""
    checkpoint = Path(checkpoint)
    folder = checkpoint if checkpoint.is_dir() else checkpoint.parent
    return next((folder / name for name in BESIDE_NAMES if (folder / name).is_file()), None)


def prompt_format_for(config: KinRTConfig, requested: str | None) -> str:
    """pi05 for a model that reads the state from the prompt, pi0 for one that takes it as one token; a requested format
    that does not fit the model is refused (its prompts would carry a state the model ignores, or lack one it needs)."""
    fitting = "pi05" if config.state_mode == "tokens" else "pi0"
    if requested is not None and requested != fitting:
        raise ExportError(
            f"--prompt-format {requested} does not fit this model (state_mode {config.state_mode!r} takes {fitting}); "
            f"pass --prompt-format {fitting} or export a checkpoint whose state_mode fits"
        )
    return fitting


def load_for_model(
    path: str | Path, config: KinRTConfig, prompt_format: str | None = None, joints: int | None = None, state_dim: int | None = None
) -> PaliGemmaTokenizer:
    """The tokenizer at `path` for a model with this config driving `joints` joints (default: config.action_dim);
    refused when the embedding table cannot hold its ids or the prompt template does not fit."""
    fmt = prompt_format_for(config, prompt_format)
    try:
        tok = PaliGemmaTokenizer.load(path, fmt, state_dim=state_dim)  # state_dim: LeRobot's padded prompt state
    except KinRTError as err:
        raise ExportError(f"--tokenizer: {err}") from None
    if tok.vocab_size > config.vocab_size:
        raise ExportError(
            f"--tokenizer {path} has {tok.vocab_size} pieces but the model's embedding table holds {config.vocab_size} "
            "(config.vocab_size): it cannot embed the tokenizer's ids; export with the tokenizer the model was trained with"
        )
    # pi0.5 writes the state in digits: ~4 tokens per joint before any task text (openpi gives pi0.5 200 tokens)
    state_tokens = max(config.action_dim if joints is None else joints, state_dim or 0) if config.state_mode == "tokens" else 0
    template = tok.length("", state_tokens)
    if template > config.max_tokens:
        raise ExportError(
            f"the model takes {config.max_tokens} prompt tokens (config.max_tokens), but openpi's {tok.format} prompt with a "
            f"{state_tokens}-joint state needs {template} before any task text; export a model with a larger max_tokens "
            "(openpi's pi0.5 uses 200)"
        )
    return tok


def copy_into(tok: PaliGemmaTokenizer, source: str | Path, folder: Path) -> Path:
    """Write the tokenizer's model file into a (staging) bundle folder: the bytes whose sha256 the spec holds, or an error."""
    data = Path(source).read_bytes()
    if hashlib.sha256(data).hexdigest() != tok.sha256:
        raise ExportError(f"{source} changed while exporting (its sha256 is no longer the one checked); export again")
    return atomic_write(folder / tok.file, data)
