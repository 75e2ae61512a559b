"""Shared fixtures. Expensive artefacts (exported bundles) are built once per test session."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pytest
from can.interfaces import virtual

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


@pytest.fixture
def no_can_leaks():
    """Fail a test that leaves a virtual CAN bus or a thread open (autouse in the CAN test folders)."""
    threads = set(threading.enumerate())
    buses = {ch: len(queues) for ch, queues in virtual.channels.items()}
    yield
    deadline = time.monotonic() + 3.0
    while True:
        left_threads = [t.name for t in threading.enumerate() if t not in threads and t.is_alive()]
        left_buses = {ch: len(q) - buses.get(ch, 0) for ch, q in virtual.channels.items() if len(q) > buses.get(ch, 0)}
        if not left_threads and not left_buses:
            return
        if time.monotonic() > deadline:
            pytest.fail(f"test left open: threads {left_threads}, virtual buses {left_buses}")
        time.sleep(0.05)
