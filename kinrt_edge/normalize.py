"""openpi-style normalization, one definition for training and the edge.

Stats per vector field (state, actions): mean, std, q01, q99 (length D).
``quantile`` (pi0.5): (x - q01) / (q99 - q01 + 1e-6) * 2 - 1;  ``zscore`` (pi0): (x - mean) / (std + 1e-6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EPS = 1e-6
MODES = ("quantile", "zscore")


@dataclass(frozen=True)
class NormStats:
    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray

    @classmethod
    def from_dict(cls, d: dict) -> "NormStats":
        return cls(*(np.asarray(d[k], dtype=np.float32) for k in ("mean", "std", "q01", "q99")))

    @classmethod
    def from_data(cls, x: np.ndarray) -> "NormStats":
        x = np.asarray(x, dtype=np.float64).reshape(-1, np.shape(x)[-1])
        return cls(*(v.astype(np.float32) for v in (x.mean(0), x.std(0), np.quantile(x, 0.01, 0), np.quantile(x, 0.99, 0))))

    def to_dict(self) -> dict:
        return {k: [float(v) for v in getattr(self, k)] for k in ("mean", "std", "q01", "q99")}

    def normalize(self, x: np.ndarray, mode: str) -> np.ndarray:
        if mode == "quantile":
            return ((x - self.q01) / (self.q99 - self.q01 + EPS) * 2.0 - 1.0).astype(np.float32)
        return ((x - self.mean) / (self.std + EPS)).astype(np.float32)

    def unnormalize(self, y: np.ndarray, mode: str) -> np.ndarray:
        if mode == "quantile":
            return ((y + 1.0) / 2.0 * (self.q99 - self.q01 + EPS) + self.q01).astype(np.float32)
        return (y * (self.std + EPS) + self.mean).astype(np.float32)
