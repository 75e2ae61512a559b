"""What each backend runs on: a checkpoint for torch, bundles for ort and ort-int8.

The user passes any of them; the missing ones are made from what was given (a random
checkpoint from `--preset`, an export of the checkpoint, an int8 variant of the fp32
bundle) inside a work folder. With a kept work folder, earlier products are reused when
they still match their source (checkpoint sha256 and steps; int8: the fp32 files' sha256).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.fsio import sha256_file, write_json
from kinrt_edge.core.manifest import MANIFEST_NAME, read_manifest
from kinrt_edge.plugins import training_side

STAMP = "sources.json"


def classify(paths: list[Path]) -> dict[str, Path]:
    """Sort the given paths into checkpoint / fp32 bundle / int8 bundle."""
    found: dict[str, Path] = {}
    for path in paths:
        if path.is_dir():
            quantization = read_manifest(path).quantization
            if quantization not in (None, "int8"):
                raise ConfigError(
                    f"{path} is quantized as {quantization}; bench compares torch, fp32 and dynamic int8: pass the fp32 bundle, "
                    f"and time the {quantization} one with python -m studies bundle_chunk"
                )
            kind = "int8" if quantization == "int8" else "fp32"
        elif path.is_file():
            kind = "checkpoint"
        else:
            raise ConfigError(f"{path} does not exist (pass a checkpoint file and/or bundle folders)")
        if kind in found:
            raise ConfigError(f"two {kind} sources given ({found[kind]} and {path}); pass at most one of each")
        found[kind] = path
    return found


def prepare(
    paths: list[Path],
    wanted: list[str] | None,
    work_dir: Path,
    preset: str | None,
    layers: int | None,
    steps: int,
    progress: Callable[[str], None] = lambda msg: None,
) -> dict[str, Path]:
    """Backend name -> path. `wanted=None`: every backend the sources allow (torch only with a checkpoint or preset)."""
    found = classify(paths)
    if found and preset:
        raise ConfigError("pass either sources or --preset, not both")
    if not found and not preset:
        raise ConfigError("nothing to benchmark: pass a checkpoint and/or bundles, or --preset (tiny, demo, paper)")
    can_export = "checkpoint" in found or preset is not None
    names = (
        wanted
        if wanted is not None
        else [n for n, ok in (("torch", can_export), ("ort", can_export or "fp32" in found), ("ort-int8", True)) if ok]
    )
    if "torch" in names and not can_export:
        raise ConfigError("the torch backend needs the checkpoint the bundle came from: `kinrt-edge bench ckpt.pt bundle/`")
    if "ort" in names and "fp32" not in found and not can_export:
        raise ConfigError("the ort backend needs an fp32 bundle (or the checkpoint to export one)")
    if "ort-int8" in names and not ({"int8", "fp32"} & set(found)) and not can_export:
        raise ConfigError("the ort-int8 backend needs an int8 bundle, an fp32 bundle to quantize or a checkpoint")

    work_dir.mkdir(parents=True, exist_ok=True)
    stamp = _read_stamp(work_dir)
    ckpt = found.get("checkpoint")
    if ckpt is None and preset is not None:
        ckpt = _random_checkpoint(work_dir, stamp, preset, layers, progress)
    out: dict[str, Path] = {}
    if "torch" in names:
        out["torch"] = ckpt
    fp32 = found.get("fp32")
    if fp32 is None and ("ort" in names or ("ort-int8" in names and "int8" not in found)):
        fp32 = _exported(ckpt, work_dir, stamp, steps, progress)
    if "ort" in names:
        out["ort"] = fp32
    if "ort-int8" in names:
        out["ort-int8"] = found.get("int8") or _quantized(fp32, work_dir, progress)
    _write_stamp(work_dir, stamp)
    return out


def _random_checkpoint(work_dir: Path, stamp: dict, preset: str, layers: int | None, progress) -> Path:
    path = work_dir / "ckpt.pt"
    key = {"preset": preset, "layers": layers, "seed": 0}
    if path.is_file() and stamp.get("random_checkpoint") == key:
        return path
    progress(f"making a random {preset} checkpoint")
    training_side("a random checkpoint").random_checkpoint(preset, layers, path)
    stamp["random_checkpoint"] = key
    return path


def _exported(ckpt: Path, work_dir: Path, stamp: dict, steps: int, progress) -> Path:
    out = work_dir / "fp32"
    key = {"checkpoint_sha256": sha256_file(ckpt), "steps": steps}
    if (out / MANIFEST_NAME).is_file() and stamp.get("fp32") == key:
        return out
    exporter = training_side("exporting the checkpoint")
    progress(f"exporting {ckpt} (T={steps})")
    exporter.export(ckpt, out, steps=steps, progress=progress)
    stamp["fp32"] = key
    return out


def _quantized(fp32: Path, work_dir: Path, progress) -> Path:
    out = work_dir / "int8"
    source_files = {name: entry.sha256 for name, entry in read_manifest(fp32).files.items()}
    if (out / MANIFEST_NAME).is_file():
        details = read_manifest(out).quantization_details or {}
        if details.get("source_files") == source_files:
            return out
    training_side("int8 quantization").quantize(fp32, out, progress=progress)
    return out


def _read_stamp(work_dir: Path) -> dict:
    try:
        return json.loads((work_dir / STAMP).read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def _write_stamp(work_dir: Path, stamp: dict) -> None:
    write_json(work_dir / STAMP, stamp)
