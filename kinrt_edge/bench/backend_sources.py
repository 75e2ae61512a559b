"""What each backend runs on: a checkpoint for torch, bundles for ort, ort-int8 and ort-METHOD.

The user passes any of them; the missing ones are made from what was given (a random
checkpoint from `--preset`, an export of the checkpoint, a variant of the fp32 bundle quantized
by METHOD, `--quantize`) inside a work folder. With a kept work folder, earlier products are reused
when they still match their source (checkpoint sha256 and steps; a variant: its method and the fp32
files' sha256).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.fsio import sha256_file, write_json
from kinrt_edge.core.manifest import MANIFEST_NAME, QUANTIZATIONS, read_manifest
from kinrt_edge.plugins import training_side

STAMP = "sources.json"
QUANTIZED = {f"ort-{method}": method for method in QUANTIZATIONS}  # backend -> the method its bundle is quantized by


def classify(paths: list[Path]) -> dict[str, Path]:
    """Sort the given paths into checkpoint / fp32 bundle / a bundle per quantization method (its name: "int8", ...)."""
    found: dict[str, Path] = {}
    for path in paths:
        if path.is_dir():
            kind = read_manifest(path).quantization or "fp32"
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
    quantize: Sequence[str] = (),
) -> dict[str, Path]:
    """Backend name -> path. `wanted=None`: every backend the sources allow (torch only with a checkpoint or preset),
    a quantized bundle given as its ort-METHOD; `quantize`: ort-METHOD backends (runner.parse_quantize) added to those."""
    found = classify(paths)
    if found and preset:
        raise ConfigError("pass either sources or --preset, not both")
    if not found and not preset:
        raise ConfigError("nothing to benchmark: pass a checkpoint and/or bundles, or --preset (tiny, demo, paper)")
    can_export = "checkpoint" in found or preset is not None
    names = list(dict.fromkeys([*(_default_names(found, can_export) if wanted is None else wanted), *quantize]))
    _check_sources(names, found, can_export)

    work_dir.mkdir(parents=True, exist_ok=True)
    stamp = _read_stamp(work_dir)
    ckpt = found.get("checkpoint")
    if ckpt is None and preset is not None:
        ckpt = _random_checkpoint(work_dir, stamp, preset, layers, progress)
    out: dict[str, Path] = {}
    if "torch" in names:
        out["torch"] = ckpt
    fp32 = found.get("fp32")
    if fp32 is None and any(n == "ort" or (n in QUANTIZED and QUANTIZED[n] not in found) for n in names):
        fp32 = _exported(ckpt, work_dir, stamp, steps, progress)
    if "ort" in names:
        out["ort"] = fp32
    for name in (n for n in names if n in QUANTIZED):
        out[name] = found.get(QUANTIZED[name]) or _quantized(fp32, work_dir, QUANTIZED[name], progress)
    _write_stamp(work_dir, stamp)
    return out


def _default_names(found: dict[str, Path], can_export: bool) -> list[str]:
    """torch with a checkpoint; ort with it or an fp32 bundle; ort-int8 from anything int8 can come from; every given variant."""
    int8_source = can_export or bool({"fp32", "int8"} & set(found))
    names = [n for n, ok in (("torch", can_export), ("ort", can_export or "fp32" in found), ("ort-int8", int8_source)) if ok]
    return names + [n for n, method in QUANTIZED.items() if method in found]


def _check_sources(names: list[str], found: dict[str, Path], can_export: bool) -> None:
    """Each wanted backend has what it runs on, or what to make it from (before anything is made)."""
    if "torch" in names and not can_export:
        raise ConfigError("the torch backend needs the checkpoint the bundle came from: `kinrt-edge bench ckpt.pt bundle/`")
    if "ort" in names and "fp32" not in found and not can_export:
        raise ConfigError("the ort backend needs an fp32 bundle (or the checkpoint to export one)")
    for name in (n for n in names if n in QUANTIZED):
        if not ({QUANTIZED[name], "fp32"} & set(found)) and not can_export:
            raise ConfigError(f"the {name} backend needs a {QUANTIZED[name]} bundle, an fp32 bundle to quantize or a checkpoint")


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


def _quantized(fp32: Path, work_dir: Path, method: str, progress) -> Path:
    out = work_dir / method  # int8: the folder earlier benches kept, so a kept work folder is still reused
    source_files = {name: entry.sha256 for name, entry in read_manifest(fp32).files.items()}
    if (out / MANIFEST_NAME).is_file():
        made = read_manifest(out)
        if made.quantization == method and (made.quantization_details or {}).get("source_files") == source_files:
            return out
    progress(f"quantizing {fp32} ({method})")
    training_side(f"{method} quantization").quantize(fp32, out, method=method, progress=progress)
    return out


def _read_stamp(work_dir: Path) -> dict:
    try:
        return json.loads((work_dir / STAMP).read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def _write_stamp(work_dir: Path, stamp: dict) -> None:
    write_json(work_dir / STAMP, stamp)
