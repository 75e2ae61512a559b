"""Alpha-balanced sampling of training frames by archetype label (the paper's section 3.3).

Frame i with label y_i gets weight w_i = n_{y_i}^-alpha, where n_k counts the
frames labelled k; batches are drawn with replacement with p_i = w_i / sum_j w_j.
A class then appears with probability P(y=k) = n_k^(1-alpha) / sum_c n_c^(1-alpha):
alpha = 0 is the data's own distribution, alpha = 1 uniform over the classes
present, and the paper's alpha = 0.5 sits between.
"""

from __future__ import annotations

import numpy as np


def _check(labels: np.ndarray, alpha: float) -> np.ndarray:
    labels = np.asarray(labels)
    if labels.ndim != 1 or labels.size == 0 or not np.issubdtype(labels.dtype, np.integer) or labels.min() < 0:
        raise ValueError("labels must be a non-empty 1-D array of non-negative integer class ids")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1] (0 = natural, 1 = uniform classes), got {alpha}")
    return labels


def sample_probabilities(labels: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """p_i = n_{y_i}^-alpha / sum_j n_{y_j}^-alpha for every frame, (N,)."""
    labels = _check(labels, alpha)
    counts = np.bincount(labels)
    weights = counts[labels].astype(np.float64) ** -alpha
    return weights / weights.sum()


def expected_class_marginal(labels: np.ndarray, alpha: float = 0.5, num_classes: int | None = None) -> np.ndarray:
    """P(y=k) = n_k^(1-alpha) / sum_c n_c^(1-alpha), (num_classes,); classes without frames get 0."""
    labels = _check(labels, alpha)
    counts = np.bincount(labels, minlength=num_classes or 0).astype(np.float64)
    mass = np.where(counts > 0, counts ** (1.0 - alpha), 0.0)  # 0**0 would give empty classes mass at alpha=1
    return mass / mass.sum()


class BalancedSampler:
    """Draws frame indices with replacement by alpha-balanced weights; seeded and resumable."""

    def __init__(self, labels: np.ndarray, alpha: float = 0.5, seed: int = 0):
        self.alpha = alpha
        self.probabilities = sample_probabilities(labels, alpha)
        self.rng = np.random.default_rng(seed)

    def draw(self, batch_size: int) -> np.ndarray:
        """batch_size frame indices, (batch_size,) int64."""
        return self.rng.choice(len(self.probabilities), size=batch_size, replace=True, p=self.probabilities)

    def state_dict(self) -> dict:
        """The generator state, to store in a checkpoint so a resumed run draws the same batches."""
        return {"alpha": self.alpha, "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        if state["alpha"] != self.alpha:
            raise ValueError(f"sampler state was saved with alpha={state['alpha']}, this sampler uses {self.alpha}")
        self.rng.bit_generator.state = state["rng"]
