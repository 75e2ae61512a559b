"""The PaliGemma SentencePiece tokenizer, used exactly as openpi does for pi0.5 and pi0 (numpy + sentencepiece).

openpi (`src/openpi/models/tokenizer.py`, `PaligemmaTokenizer`) writes prompts as:

    cleaned  = prompt.strip() with "_" and newlines as spaces (no lowercasing)
    pi05:      encode(f"Task: {cleaned}, State: {bins};\\nAction: ", BOS)   bins = digitize(state) - 1, space-joined
    pi0:       encode(cleaned, BOS) + encode("\\n")                          the state goes to the action expert instead

padded with id 0 to max_tokens under a boolean mask. The `.model` file travels in the bundle (listed and hashed like the
graphs, and its sha256 is part of the spec, hence of the graphs' contract digest); the word-level `tokenizer.Tokenizer`
stays for the demo models. Same interface as that one: `spec`, `vocab_size`, `length`, `tokenize`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import sentencepiece

from kinrt_edge.core.errors import BundleError, ObservationError
from kinrt_edge.core.tokenizer import padded

TYPE = "sentencepiece"
FORMATS = ("pi05", "pi0")
BUNDLE_FILE = "paligemma_tokenizer.model"  # its name inside a bundle (openpi's name), whatever the source file was called

_BIN_EDGES = np.linspace(-1.0, 1.0, 256 + 1)[:-1]


def state_bins(normalized_state: np.ndarray) -> np.ndarray:
    """openpi's pi0.5 state bins: digitize(state, linspace(-1, 1, 257)[:-1]) - 1. Not clipped, as in openpi (the model
    was trained that way): a value above 1 gives 255, one below -1 gives -1 (written "-1")."""
    return np.digitize(np.asarray(normalized_state), _BIN_EDGES) - 1


def clean(prompt: str) -> str:
    return prompt.strip().replace("_", " ").replace("\n", " ")


@dataclass(frozen=True)
class PaliGemmaTokenizer:
    file: str  # the model file's name inside the bundle
    format: str  # "pi05" | "pi0"
    sha256: str  # of the model file
    processor: sentencepiece.SentencePieceProcessor = field(compare=False, repr=False)
    # pi05: the state is zero-padded to this many values before it is written (LeRobot pads to max_state_dim, 32;
    # openpi writes the robot's own); None: as given
    state_dim: int | None = None

    @classmethod
    def load(
        cls, path: str | Path, format: str, sha256: str | None = None, file: str = BUNDLE_FILE, state_dim: int | None = None
    ) -> PaliGemmaTokenizer:
        """Read a SentencePiece `.model` file. The bytes are hashed and parsed from the same read, so the model used is
        the one whose sha256 was checked (``sha256``: the expected one, e.g. the manifest's)."""
        path = Path(path)
        if format not in FORMATS:
            raise BundleError(f"unknown prompt format {format!r} for the SentencePiece tokenizer; choose one of {list(FORMATS)}")
        if not path.is_file():
            raise BundleError(f"tokenizer file {path} is missing; copy the whole bundle folder again (or pass the .model file)")
        data = path.read_bytes()
        digest = hashlib.sha256(data).hexdigest()
        if sha256 is not None and digest != sha256:
            raise BundleError(f"{path}: sha256 does not match the manifest's tokenizer (file altered or corrupted); re-copy the bundle")
        processor = sentencepiece.SentencePieceProcessor()
        try:
            processor.LoadFromSerializedProto(data)
        except (RuntimeError, OSError) as err:
            raise BundleError(
                f"{path} is not a SentencePiece model ({str(err).strip()}); give the paligemma_tokenizer.model file"
            ) from None
        if processor.bos_id() < 0:  # openpi's prompts start with BOS; a model without one would silently drop it
            raise BundleError(f"{path}: this SentencePiece model has no BOS piece; openpi's prompts need one (paligemma_tokenizer.model)")
        if state_dim is not None and (isinstance(state_dim, bool) or not isinstance(state_dim, int) or not 1 <= state_dim <= 256):
            raise BundleError(f"tokenizer state_dim {state_dim!r} is not a count of state values (1 to 256); re-export the bundle")
        return cls(file=file, format=format, sha256=digest, processor=processor, state_dim=state_dim)

    @classmethod
    def from_spec(cls, spec: dict, root: Path | None) -> PaliGemmaTokenizer:
        """The tokenizer a manifest's spec names, its file read from the bundle folder ``root`` and checked against the spec."""
        if root is None:
            raise BundleError("a SentencePiece tokenizer is read from its bundle folder; load the manifest from the bundle")
        missing = [k for k in ("file", "format", "vocab_size", "sha256") if k not in spec]
        if missing:
            raise BundleError(f"tokenizer spec lacks {', '.join(map(repr, missing))}; re-export the bundle")
        if spec["format"] not in FORMATS:
            raise BundleError(f"tokenizer format {spec['format']!r} is unknown; this kinrt-edge reads {list(FORMATS)}")
        name = str(spec["file"])
        if not name or "/" in name or "\\" in name or name in (".", ".."):
            raise BundleError(f"tokenizer file {name!r} is not a plain file name inside the bundle; re-export the bundle")
        tok = cls.load(root / name, spec["format"], sha256=str(spec["sha256"]), file=name, state_dim=spec.get("state_dim"))
        if tok.vocab_size != spec["vocab_size"]:
            raise BundleError(f"{root / name} has {tok.vocab_size} pieces, the manifest says {spec['vocab_size']!r}; re-export the bundle")
        return tok

    @property
    def vocab_size(self) -> int:
        return self.processor.get_piece_size()

    @property
    def state_in_prompt(self) -> bool:
        """pi0.5 writes the state into the prompt; pi0 feeds it to the action expert (a `linear` state model here)."""
        return self.format == "pi05"

    def spec(self) -> dict:
        spec = {"type": TYPE, "file": self.file, "format": self.format, "vocab_size": self.vocab_size, "sha256": self.sha256}
        return spec if self.state_dim is None else {**spec, "state_dim": self.state_dim}

    def _ids(self, task: str, bins: list[str] | None) -> list[int]:
        text = clean(task)
        if self.format == "pi05":
            return self.processor.encode(f"Task: {text}, State: {' '.join(bins)};\nAction: ", add_bos=True)
        return self.processor.encode(text, add_bos=True) + self.processor.encode("\n")

    @cached_property
    def _longest_bins(self) -> tuple[str, str]:
        """The bin texts with the most pieces, inside the state and last (followed by ';'). SentencePiece splits at
        whitespace by default (Gemma's does), so each bin is encoded on its own and these give the longest state."""
        candidates = [str(b) for b in range(-1, 256)]
        longest = lambda suffix: max(candidates, key=lambda b: len(self.processor.encode(f" {b}{suffix}")))
        return longest(""), longest(";")

    def length(self, task: str, state_tokens: int = 0) -> int:
        """How many tokens `tokenize` needs for this prompt with ``state_tokens`` state values, at the longest state."""
        if self.format == "pi0" or not state_tokens:
            return len(self._ids(task, []))
        state_tokens = max(state_tokens, self.state_dim or 0)
        inner, last = self._longest_bins
        return len(self._ids(task, [inner] * (state_tokens - 1) + [last]))

    def tokenize(self, task: str, max_tokens: int, normalized_state: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Encode a prompt -> (tokens (max_tokens,) int64, mask (max_tokens,) bool); padding at the end."""
        if (normalized_state is not None) != self.state_in_prompt:  # the manifest ties the format to the model's state mode
            raise ObservationError(
                f"the {self.format} prompt format {'needs' if self.state_in_prompt else 'takes no'} state in the prompt; "
                "export with --prompt-format pi05 for a `tokens` state model, pi0 for a `linear` one"
            )
        if normalized_state is not None and self.state_dim is not None and len(normalized_state) < self.state_dim:
            normalized_state = np.concatenate([normalized_state, np.zeros(self.state_dim - len(normalized_state), np.float32)])
        bins = None if normalized_state is None else [str(b) for b in state_bins(normalized_state)]
        # openpi truncates a long prompt with a warning, which would cut the state and "Action: " off and let the
        # robot act on a garbled observation: refused instead, like the word tokenizer (the robot checks first).
        return padded(self._ids(task, bins), max_tokens, task)
