"""A path read from a user's file resolves inside that file's folder: the one check every reader of such paths uses.

    path = contained_path(folder, "stats.safetensors", source=pipeline, field="state_file", error=ExportError)

Refused, as one ``error`` naming the file, the field, the value and what is expected: a value that is not a non-empty
string, an absolute path, a path whose resolution (``..``, or any symlink on the way) leaves ``folder``, and a path
that exists but is not a regular file (``/dev/zero``, a FIFO, a folder). A missing file is returned as it is: the
caller says what is missing in its own words.
"""

from __future__ import annotations

import os
from pathlib import Path

from kinrt_edge.core.errors import KinRTError


def contained_path(
    folder: str | os.PathLike, value, *, source: str | os.PathLike, field: str, error: type[KinRTError] = KinRTError
) -> Path:
    """``folder / value`` resolved (symlinks followed, so what is opened is what was checked), if it stays inside."""
    folder = Path(folder)

    def refuse(why: str) -> KinRTError:
        return error(f"{source}: {field} {value!r} {why}; expected a relative path to a regular file inside {folder}")

    if not isinstance(value, str) or not value.strip():
        raise refuse("is not a non-empty string")
    if "\0" in value:
        raise refuse("holds a NUL byte")
    if Path(value).is_absolute():
        raise refuse("is absolute")
    try:
        root = folder.resolve(strict=True)
        path = (folder / value).resolve()
        if not path.is_relative_to(root):
            raise refuse(f"leads outside the folder (to {path})")
        if path.exists() and not path.is_file():
            raise refuse("is not a regular file")
    except (OSError, RuntimeError) as err:  # a symlink loop, a name too long
        raise refuse(f"cannot be resolved ({type(err).__name__}: {err})") from None
    return path
