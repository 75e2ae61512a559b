"""What a command may write over: nothing the user has is replaced by the wrong kind of file.

Every command that writes a named output (``calibrate -o``, ``cluster -o``, ``train -o``, ``collect -o``)
asks ``check_output`` first, before any work: an absent path (or an empty folder) is written, one of the
command's own kind is replaced only where ``force`` allows it, anything else is refused with one error
saying what is there, what the command writes and what to do.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import tomllib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.text import shorten

MAX_TOML_BYTES = 1 << 20


def check_output(
    path: str | os.PathLike,
    kind: str,
    is_own_kind: Callable[[Path], bool],
    force: bool,
    *,
    command: str,
    option: str = "-o",
) -> bool:
    """Refuse ``path`` unless it is absent, an empty folder, or holds ``kind`` (``is_own_kind``) and ``force`` is given;
    return whether one of the command's own kind is there. ``kind`` reads in a sentence: "a calibration file"."""
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        return False
    if path.is_dir() and not path.is_symlink() and not any(path.iterdir()):
        return False
    where = f"{option} {shorten(path)}"
    if not path.is_symlink() and is_own_kind(path):
        if not force:
            raise ConfigError(f"{where} already holds {kind}; pass --force to replace it, or choose another {option}")
        return True
    raise ConfigError(
        f"{where} is {describe(path)}, not {kind}; `{command}` writes {kind} and never replaces anything else, "
        f"--force or not: choose another {option}, or move it away yourself"
    )


def describe(path: Path) -> str:
    """What a user's file or folder looks like, in a few words, for an error message."""
    if path.is_symlink():
        return f"a symbolic link (to {shorten(os.readlink(path))})"
    if path.is_dir():
        for marker, what in (
            ("manifest.json", "a policy bundle folder"),
            ("dataset.json", "a kinrt-edge dataset folder"),
            ("meta/info.json", "a LeRobot dataset folder"),
        ):
            if (path / marker).is_file():
                return what
        entries = sorted(p.name for p in path.iterdir())
        shown = ", ".join(entries[:3]) + (f" and {len(entries) - 3} more" if len(entries) > 3 else "")
        return f"a folder holding {shown}"
    if not path.is_file():
        return "not a regular file"
    size = path.stat().st_size
    if path.suffix.lower() == ".toml":
        data = read_toml(path)
        if data is not None and "motor" in data:
            return "a motor table"
        if data is not None and "joint" in data and "format" in data:
            return "a calibration file"
    with open(path, "rb") as f:
        head = f.read(4)
    if head == b"PK\x03\x04":
        return f"a zip archive of {size} bytes (a .npz or torch file of another kind)"
    return f"a file of {size} bytes"


def read_toml(path: Path) -> dict | None:
    """A TOML file's content, or None when it is not TOML (for recognizing a file, never for reading it)."""
    try:
        if path.stat().st_size > MAX_TOML_BYTES:  # a motor table or calibration is a few kB: never read a big file whole
            return None
        return tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None


@contextmanager
def replacing_folder(path: str | os.PathLike, replace: bool) -> Iterator[Path]:
    """The folder to fill: ``path`` itself, or with ``replace`` a new folder beside it that takes its place only once
    the body finished; an error or Ctrl-C leaves the old folder as it was and removes the new one."""
    path = Path(path)
    if not replace:
        yield path
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.new-"))
    try:
        yield stage
        old = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.old-"))
        os.replace(path, old / path.name)  # set aside, then the finished folder takes its name
        try:
            os.replace(stage, path)
        except BaseException:
            os.replace(old / path.name, path)  # put the old one back
            old.rmdir()
            raise
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
