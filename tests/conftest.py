"""Shared fixtures. Expensive artefacts (exported bundles) are built once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """A random tiny checkpoint written by the CLI, as a user would."""
    from typer.testing import CliRunner

    from kinrt_edge.cli import app

    path = tmp_path_factory.mktemp("ckpt") / "ckpt.pt"
    result = CliRunner().invoke(app, ["init-checkpoint", "--preset", "tiny", "-o", str(path), "--seed", "0"])
    assert result.exit_code == 0, result.output
    return path


@pytest.fixture(scope="session")
def tiny_bundle(tiny_checkpoint, tmp_path_factory) -> Path:
    """`kinrt-edge export` of the tiny checkpoint (read-only for tests: copy it before tampering)."""
    from typer.testing import CliRunner

    from kinrt_edge.cli import app

    out = tmp_path_factory.mktemp("bundle") / "tiny"
    result = CliRunner().invoke(app, ["export", str(tiny_checkpoint), "-o", str(out)])
    assert result.exit_code == 0, result.output
    return out
