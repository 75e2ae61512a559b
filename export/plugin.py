"""The training-side services the edge CLI reaches through the `kinrt_edge.training` entry point
(see `kinrt_edge/plugins.py`): the torch policy for `bench` and `eval --torch`, and the checkpoints,
exports and quantized variants `bench` makes when it is given less than every backend needs."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch

from export.checkpoint import random_checkpoint as _random
from export.checkpoint import save_checkpoint
from export.exporter import export_bundle
from export.quantize import quantize_bundle
from export.torch_backend import TorchPolicy
from kinrt_edge.core.manifest import Manifest


def torch_policy(checkpoint: Path, steps: int, threads: int | None = None) -> TorchPolicy:
    return TorchPolicy(checkpoint, steps=steps, threads=threads)


def torch_settings() -> dict:
    """The torch build and thread count a benchmark ran with."""
    return {"torch": torch.__version__, "torch_threads": torch.get_num_threads()}


def random_checkpoint(preset: str, layers: int | None, path: Path) -> None:
    save_checkpoint(_random(preset, 0, layers=layers), path)


def export(checkpoint: Path, out_dir: Path, steps: int, progress: Callable[[str], None]) -> Manifest:
    return export_bundle(checkpoint, out_dir, steps=steps, force=True, progress=progress)


def quantize(bundle: Path, out_dir: Path, method: str, progress: Callable[[str], None]) -> Manifest:
    """The bench's ``method`` variant (`export --quantize` METHOD): timed whatever its fidelity, which the bench measures
    and reports beside it (the gate that refuses to write a variant is export's)."""
    return quantize_bundle(
        bundle, out_dir, method=method, force=True, progress=progress, max_err_pct_range=float("inf"), min_router_agreement=0.0
    )
