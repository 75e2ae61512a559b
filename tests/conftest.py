"""Shared fixtures. Expensive artefacts (exported bundles) are built once per test session."""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import sentencepiece
from can.interfaces import virtual

from kinrt_edge.core import tasks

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


@pytest.fixture(scope="session")
def held_out_demos(tmp_path_factory) -> Path:
    """A small recorded demonstration set (one press_button episode): real frames for the fidelity gate."""
    from kinrt_edge.sim.collect import collect

    root = tmp_path_factory.mktemp("heldout") / "demos"
    collect(root, ["press_button"], 1, image_size=32, seed=700)
    return root


@pytest.fixture(scope="session")
def tiny_bundle_unfused(tiny_checkpoint, tmp_path_factory) -> Path:
    """`kinrt-edge export --no-fuse` of the tiny checkpoint: the graphs as traced, before export/fusions.py."""
    from typer.testing import CliRunner

    from kinrt_edge.cli import app

    out = tmp_path_factory.mktemp("unfused") / "tiny"
    result = CliRunner().invoke(app, ["export", str(tiny_checkpoint), "-o", str(out), "--no-fuse"])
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


SP_VOCAB = 400  # pieces of the test SentencePiece model (openpi's PaliGemma one has 257,152)


@pytest.fixture(scope="session")
def sp_model(tmp_path_factory):
    """A small SentencePiece model trained on DIYRobot-like openpi prompts, set up like Gemma's (identity normalization,
    no dummy prefix, digits split, byte fallback; ids 0 pad, 1 eos, 2 bos, 3 unk)."""
    folder = tmp_path_factory.mktemp("sp")
    rng = random.Random(0)
    prompts = [*tasks.PROMPTS.values(), *tasks.DEMO_PROMPTS.values()]
    lines = [f"Task: {p}, State: {' '.join(str(rng.randrange(256)) for _ in range(14))};" for _ in range(30) for p in prompts]
    (folder / "corpus.txt").write_text("\n".join(lines + ["Action: "] * 10))
    sentencepiece.SentencePieceTrainer.train(
        input=str(folder / "corpus.txt"),
        model_prefix=str(folder / "paligemma_tokenizer"),
        vocab_size=SP_VOCAB,
        model_type="bpe",
        byte_fallback=True,
        split_digits=True,
        pad_id=0,
        eos_id=1,
        bos_id=2,
        unk_id=3,
        normalization_rule_name="identity",
        add_dummy_prefix=False,
        remove_extra_whitespaces=False,
        allow_whitespace_only_pieces=True,
        minloglevel=2,
    )
    return folder / "paligemma_tokenizer.model"


@dataclass
class ServeProcess:
    proc: subprocess.Popen
    url: str = ""  # ws://127.0.0.1:PORT once it listens
    stderr: list[str] = field(default_factory=list)  # its lines so far (a reader thread drains the pipe)


@pytest.fixture
def serve_process(tiny_bundle):
    """`kinrt-edge serve` of the tiny bundle in a process of its own (killable, interruptible), on a free loopback port."""
    cmd = [sys.executable, "-m", "kinrt_edge.cli", "serve", str(tiny_bundle), "--host", "127.0.0.1", "--port", "0", "--threads", "1"]
    # Ctrl-C as from a terminal: a shell that starts pytest in the background has it ignore SIGINT, which its
    # children inherit (the ignored disposition survives exec), and the server would never see the test's SIGINT
    as_from_a_terminal = lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)  # noqa: E731
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, preexec_fn=as_from_a_terminal)
    served = ServeProcess(proc)

    def read():
        for line in served.proc.stderr:
            served.stderr.append(line)
            match = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
            if match and not served.url:
                served.url = match.group(0)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    deadline = time.monotonic() + 60
    while not served.url and served.proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    try:
        assert served.url, f"kinrt-edge serve did not start: {''.join(served.stderr)[-2000:]}"
        yield served
    finally:
        served.proc.kill()
        served.proc.wait(timeout=30)
        reader.join(timeout=10)
