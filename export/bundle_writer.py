"""Write ONNX graphs into a bundle folder with their weights as external data.

Every initializer above a small size goes to a `.data` file at a 4 KiB-aligned offset
(ORT can memory-map aligned external data, and a >2 GB model never has to fit in one
protobuf). Tensors that are byte-identical in every expert graph go to one
`experts_shared.data`; each expert's own weights go to `expert_<k>.data`.
"""

from __future__ import annotations

import contextlib
import gc
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import onnx_ir as ir

from kinrt_edge.core.errors import ExportError
from kinrt_edge.core.graph_io import GraphSpec, TensorSpec
from kinrt_edge.core.manifest import KIND, MANIFEST_NAME

ALIGN = 4096
INLINE_BYTES = 1024  # smaller tensors stay inside the .onnx file


class DataFile:
    """An append-only external-data file: tensor bytes at aligned offsets."""

    def __init__(self, path: Path):
        self.path = path
        self.file = open(path, "wb")
        self.offset = 0

    def append(self, data: bytes) -> int:
        pad = (-self.offset) % ALIGN
        self.file.write(b"\0" * pad)
        self.offset += pad
        start = self.offset
        self.file.write(data)
        self.offset += len(data)
        return start

    def close(self) -> None:
        self.file.close()


def _big(model: ir.Model) -> list[ir.Value]:
    return [v for v in model.graph.initializers.values() if v.const_value.nbytes >= INLINE_BYTES]


def _point_at(value: ir.Value, location: str, offset: int, length: int, root: Path) -> None:
    """The initializer reads (file, offset, length) instead of holding its bytes, which are freed."""
    tensor = value.const_value
    value.const_value = ir.ExternalTensor(location, offset, length, tensor.dtype, shape=tensor.shape, name=value.name, base_dir=root)


def _move_to(value: ir.Value, data: DataFile, root: Path) -> tuple[str, int, int]:
    """Append the initializer's bytes to ``data`` (one tensor in memory at a time) and point the graph at them."""
    raw = value.const_value.tobytes()
    place = (data.path.name, data.append(raw), len(raw))
    _point_at(value, *place, root)
    return place


def write_graph(model: ir.Model, root: Path, name: str) -> None:
    """One graph with its own data file: `<name>.onnx` + `<name>.data`."""
    data = DataFile(root / f"{name}.data")
    for value in _big(model):
        _move_to(value, data, root)
    data.close()
    ir.save(model, root / f"{name}.onnx")


def write_expert_graphs(build: Callable[[int], ir.Model], count: int, root: Path) -> dict:
    """``count`` expert graphs sharing one data file for the weights every one of them has byte for byte; ``build(k)``
    makes graph k. Each is built twice (to find the common weights, then to write it) and dropped in between, so
    only one expert's own weights are in memory at a time, whatever the model's size. Returns the manifest's figures."""
    digests = lambda m: {v.name: hashlib.sha256(v.const_value.tobytes()).digest() for v in _big(m)}  # noqa: E731
    first = digests(build(0))
    common = set(first)
    for k in range(1, count):
        mine = digests(build(k))
        common = {n for n in common if mine.get(n) == first[n]}
        gc.collect()  # a graph is a web of reference cycles: its weights go only when collected
    shared, shared_place, own_bytes = DataFile(root / "experts_shared.data"), {}, 0
    for k in range(count):
        model, own = build(k), DataFile(root / f"expert_{k}.data")
        for value in _big(model):
            if value.name not in common:
                own_bytes += _move_to(value, own, root)[2]
            elif value.name in shared_place:
                _point_at(value, *shared_place[value.name], root)
            else:
                shared_place[value.name] = _move_to(value, shared, root)
        own.close()
        ir.save(model, root / f"expert_{k}.onnx")
        del model
        gc.collect()
    shared.close()
    shared_bytes = sum(length for _, _, length in shared_place.values())
    return {"shared_bytes": shared_bytes, "per_expert_bytes": own_bytes // max(count, 1), "shared_tensors": len(shared_place)}


def graph_spec(model: ir.Model, file: str) -> GraphSpec:
    """The manifest's record of a graph: its file, and the names, shapes and dtypes of its inputs and outputs."""

    def spec(v: ir.Value) -> TensorSpec:
        return TensorSpec(v.name, tuple(int(d) for d in v.shape), v.dtype.name.lower())

    return GraphSpec(file, tuple(spec(v) for v in model.graph.inputs), tuple(spec(v) for v in model.graph.outputs))


# Hidden folders an export makes beside its target: `.<name>.<kind>-XXXX` (the CLI adds "fp32").
STAGING_KINDS = ("tmp", "old", "work")


def check_target(out_dir: Path, force: bool) -> None:
    """Refuse a target that is not ours to replace (checked before any expensive work, and again just before
    the replacement). Only a bundle (with --force) or an empty folder is replaced; anything else is refused."""
    problem = target_problem(Path(out_dir), force)
    if problem:
        raise ExportError(problem)


def target_problem(out_dir: Path, force: bool) -> str | None:
    """Why `out_dir` must not be replaced, or None when it may (absent, an empty folder, a bundle with --force)."""
    if out_dir.is_symlink():
        return f"{out_dir} is a symbolic link (to {os.readlink(out_dir)}); export to a real path (-o), not through a link"
    if not out_dir.exists():
        return None
    if not out_dir.is_dir():
        return f"{out_dir} is a file, not a bundle folder; choose another output folder (-o) or move the file away yourself"
    entries = sorted(p.name for p in out_dir.iterdir())
    if not entries:
        return None
    listed = _bundle_files(out_dir)
    if listed is None:
        shown = ", ".join(entries[:3]) + (f" and {len(entries) - 3} more" if len(entries) > 3 else "")
        return (
            f"{out_dir} is not a kinrt bundle (no {MANIFEST_NAME} of kind {KIND!r}) and holds {shown}; "
            "export only replaces a bundle or an empty folder: choose another output folder (-o)"
        )
    foreign = [name for name in entries if name not in listed]
    if foreign:
        return (
            f"{out_dir} is a bundle but also holds {', '.join(foreign[:3])}, which its manifest does not list; "
            "move them out of the folder before replacing the bundle"
        )
    if not force:
        return f"{out_dir} already exists; pass --force to replace it (the old bundle is kept until the new one is complete)"
    return None


def _bundle_files(folder: Path) -> set[str] | None:
    """The names a bundle folder may hold (its manifest and the files it lists), or None when it is no bundle.
    Only the manifest's kind is required, so a bundle of an older format can still be replaced."""
    try:
        data = json.loads((folder / MANIFEST_NAME).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("kind") != KIND:
        return None
    files = data.get("files")
    return {MANIFEST_NAME, *(files if isinstance(files, dict) else ())}


def remove_stale_staging(out_dir: Path, kinds: tuple[str, ...] = STAGING_KINDS) -> None:
    """Remove what earlier, killed exports to this target left beside it (`.<name>.<kind>-*` folders)."""
    out_dir = Path(os.path.abspath(out_dir))
    if not out_dir.parent.is_dir():
        return
    for path in out_dir.parent.iterdir():
        if any(path.name.startswith(f".{out_dir.name}.{kind}-") for kind in kinds) and path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)


@contextlib.contextmanager
def staged_bundle(out_dir: Path):
    """A temporary folder beside ``out_dir`` to build a bundle in: moved into place when the block
    succeeds, removed when it fails, so a failed export never leaves a half-written bundle behind."""
    out_dir = Path(os.path.abspath(out_dir))  # `-o .` still has a parent to stage in
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.tmp-"))
    tmp.chmod(0o755)
    try:
        yield tmp
        replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def replace_dir(new: Path, target: Path) -> None:
    """Move a finished bundle into place; an existing one is removed only after the new one is there.
    The target is checked again: something may have appeared there while the export ran."""
    check_target(target, force=True)
    if target.is_dir() and any(target.iterdir()):  # a bundle (checked above)
        old = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.old-"))
        old.rmdir()
        target.rename(old)
        new.rename(target)
        shutil.rmtree(old, ignore_errors=True)
    else:  # absent or empty: rename replaces an empty folder and fails on one that is no longer empty
        new.rename(target)
