"""Prompt tokenizer shared by training and the edge runtime (numpy only).

Word-level with a byte fallback, plus 256 state-bin tokens. The vocabulary is a word list
carried by the checkpoint and the bundle manifest, so nothing is downloaded and a word
outside it still encodes (as its UTF-8 bytes). Token ids:

    0 PAD, 1 BOS, 2 EOS | 3..258 bytes | 259..514 state bins | 515.. words

pi0.5 writes the discretized state into the prompt; with ``state_mode="tokens"`` we do the
same, as dedicated bin tokens instead of decimal digits:

    BOS task : <task words> , state : <s_0> ... <s_13> ; action :

With ``state_mode="linear"`` the state tokens are left out and the state enters the prefix
as one projected token instead (the model config decides).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from kinrt_edge.core.errors import ObservationError
from kinrt_edge.core.tasks import PARAPHRASES
from kinrt_edge.core.text import shorten

PAD, BOS, EOS = 0, 1, 2
BYTE_OFFSET = 3
STATE_BINS = 256
STATE_OFFSET = BYTE_OFFSET + 256
WORD_OFFSET = STATE_OFFSET + STATE_BINS  # 515
TYPE = "words+bytes+state-bins"

# Template words, the DIYRobot tasks' vocabulary and common manipulation words; the last line holds the words of the
# DIYRobot's own prompts, then come the words of their paraphrases (core/tasks.py) in order of appearance, appended so
# the ids of the words before them stay. A bundle carries its own list, so growing this one changes only new models.
_WORD = re.compile(r"[a-z0-9]+|[^\sa-z0-9]")
BASE_WORDS: tuple[str, ...] = tuple(
    dict.fromkeys(
        """
task state action : , ; . the a an and it to of with on in into onto from up down over off out
left right both arm arms hand gripper grippers pick place put move push pull press rotate turn lift lower
open close hold hand handover give take grasp release drop slide insert stack flip
pen box book screwdriver bottle button region green red blue yellow table cup block
- black perform holder side pill center notebook 90 degree clockwise rotation using pad beside once switch indicator light
""".split()
        + [w for variants in PARAPHRASES.values() for p in variants for w in _WORD.findall(p.lower())]
    )
)


def discretize_state(normalized_state: np.ndarray) -> np.ndarray:
    """Normalized state in [-1, 1] -> bin ids 0..255 (pi0.5's 256 uniform bins)."""
    edges = np.linspace(-1.0, 1.0, STATE_BINS + 1)[:-1]
    clipped = np.clip(np.asarray(normalized_state, dtype=np.float64), -1.0, 1.0)
    return (np.digitize(clipped, edges) - 1).astype(np.int64)


@dataclass(frozen=True)
class Tokenizer:
    words: tuple[str, ...] = BASE_WORDS

    @property
    def vocab_size(self) -> int:
        return WORD_OFFSET + len(self.words)

    def spec(self) -> dict:
        return {"type": TYPE, "version": 2, "words": list(self.words), "vocab_size": self.vocab_size, "state_bins": STATE_BINS}

    @classmethod
    def from_spec(cls, spec: dict) -> Tokenizer:
        if not isinstance(spec, dict) or spec.get("type") != TYPE or not isinstance(spec.get("words"), list):
            raise ObservationError(f"unknown tokenizer {spec!r}; this kinrt-edge has {TYPE!r}")
        return cls(tuple(spec["words"]))

    @cached_property
    def _index(self) -> dict[str, int]:  # built once, not per prompt (tokenize runs every chunk)
        return {w: WORD_OFFSET + i for i, w in enumerate(self.words)}

    def encode_text(self, text: str) -> list[int]:
        index = self._index
        ids: list[int] = []
        for piece in _WORD.findall(text.lower().replace("_", " ")):
            ids += [index[piece]] if piece in index else [BYTE_OFFSET + b for b in piece.encode("utf-8")]
        return ids

    def _ids(self, task: str, state_ids: list[int] | None) -> list[int]:
        if state_ids is None:
            return [BOS, *self.encode_text(f"task: {task}; action:")]
        return [BOS, *self.encode_text(f"task: {task}, state:"), *state_ids, *self.encode_text("; action:")]

    def length(self, task: str, state_tokens: int = 0) -> int:
        """How many tokens `tokenize` needs for this prompt, with ``state_tokens`` state bins in it (0: no state)."""
        return len(self._ids(task, [STATE_OFFSET] * state_tokens if state_tokens else None))

    def tokenize(self, task: str, max_tokens: int, normalized_state: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Encode a prompt -> (tokens (max_tokens,) int64, mask (max_tokens,) bool); padding at the end."""
        state_ids = None if normalized_state is None else (STATE_OFFSET + discretize_state(normalized_state)).tolist()
        return padded(self._ids(task, state_ids), max_tokens, task)


def padded(ids: list[int], max_tokens: int, task: str) -> tuple[np.ndarray, np.ndarray]:
    """Token ids -> (tokens (max_tokens,) int64, mask (max_tokens,) bool), padded with id 0 (PAD) at the end; a prompt
    longer than the model takes is refused, never truncated (that would cut the state and "action:" off)."""
    if len(ids) > max_tokens:
        raise ObservationError(
            f"prompt {shorten(task)!r} needs {len(ids)} tokens but the model takes at most {max_tokens}; "
            "shorten the prompt or train/export with a larger max_tokens"
        )
    tokens = np.full(max_tokens, PAD, dtype=np.int64)
    tokens[: len(ids)] = ids
    mask = np.zeros(max_tokens, dtype=bool)
    mask[: len(ids)] = True
    return tokens, mask


DEFAULT = Tokenizer()
