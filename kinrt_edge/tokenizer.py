"""Prompt tokenizer shared by training and the edge runtime (numpy only).

Byte-level text plus 256 state-bin tokens, so no vocabulary file has to be
downloaded and any prompt can be encoded. pi0.5 writes the discretized state
into the prompt; with ``state_mode="tokens"`` we do the same, as dedicated
bin tokens instead of decimal digits:

    BOS "Task: {task}, State: " <s_0> ... <s_13> ";\\nAction: "

With ``state_mode="linear"`` the state tokens are left out and the state
enters the prefix as one projected token instead (the model config decides).
"""

from __future__ import annotations

import numpy as np

from kinrt_edge.errors import ObservationError

PAD, BOS, EOS = 0, 1, 2
BYTE_OFFSET = 3
STATE_BINS = 256
STATE_OFFSET = BYTE_OFFSET + 256
VOCAB_SIZE = STATE_OFFSET + STATE_BINS  # 515

SPEC = {"type": "bytes+state-bins", "vocab_size": VOCAB_SIZE, "state_bins": STATE_BINS, "version": 1}


def discretize_state(normalized_state: np.ndarray) -> np.ndarray:
    """Normalized state in [-1, 1] -> bin ids 0..255 (pi0.5's 256 uniform bins)."""
    edges = np.linspace(-1.0, 1.0, STATE_BINS + 1)[:-1]
    clipped = np.clip(np.asarray(normalized_state, dtype=np.float64), -1.0, 1.0)
    return (np.digitize(clipped, edges) - 1).astype(np.int64)


def _bytes(text: str) -> list[int]:
    return [BYTE_OFFSET + b for b in text.encode("utf-8")]


def tokenize(task: str, max_tokens: int, normalized_state: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Encode a prompt -> (tokens (max_tokens,) int64, mask (max_tokens,) bool); padding at the end."""
    task = task.strip().replace("_", " ").lower()
    if normalized_state is None:
        ids = [BOS, *_bytes(f"Task: {task};\nAction: ")]
    else:
        state_ids = (STATE_OFFSET + discretize_state(normalized_state)).tolist()
        ids = [BOS, *_bytes(f"Task: {task}, State: "), *state_ids, *_bytes(";\nAction: ")]
    if len(ids) > max_tokens:
        raise ObservationError(
            f"prompt {task!r} needs {len(ids)} tokens but the model takes at most {max_tokens}; "
            "shorten the prompt or train/export with a larger max_tokens"
        )
    tokens = np.full(max_tokens, PAD, dtype=np.int64)
    tokens[: len(ids)] = ids
    mask = np.zeros(max_tokens, dtype=bool)
    mask[: len(ids)] = True
    return tokens, mask
