"""A bundle folder and its `manifest.json`: the one contract between `export/` and `kinrt_edge/`.

    bundle/
      manifest.json          format version, config, graph IO specs, norm stats, names, sha256 of every file, parity
      prefix.onnx  + prefix.data            vision + prefix stream + router
      expert_<k>.onnx + expert_<k>.data     expert k's folded FFN weights (the part that differs)
      experts_shared.data                   weights every expert graph shares, stored once

Loading verifies the version and every file's sha256 before anything runs, so a truncated,
altered or missing file is one clear BundleError naming it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

from kinrt_edge.errors import BundleError

MANIFEST_NAME = "manifest.json"
BUNDLE_VERSION = 1
KIND = "kinrt-bundle"


def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def default_bundle_dir() -> Path:
    """The bundle shipped inside the package (the trained demo policy), used when no bundle is given."""
    return Path(__file__).parent / "assets" / "default_bundle"


@dataclass(frozen=True)
class Manifest:
    root: Path
    data: dict

    # -- the fields the runtime and the robot loops read
    @property
    def config(self) -> dict:
        return self.data["config"]

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self.data["joint_names"])

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(self.data["camera_names"])

    @property
    def horizon(self) -> int:
        return int(self.config["horizon"])

    @property
    def action_dim(self) -> int:
        return int(self.config["action_dim"])

    @property
    def control_hz(self) -> float:
        return float(self.config["control_hz"])

    @property
    def image_size(self) -> int:
        return int(self.config["image_size"])

    @property
    def max_tokens(self) -> int:
        return int(self.config["max_tokens"])

    @property
    def num_experts(self) -> int:
        return len(self.data["graphs"]["experts"])

    @property
    def steps(self) -> int:
        return int(self.data["steps"])

    @property
    def quantization(self) -> str | None:
        return self.data.get("quantization")

    @cached_property
    def graphs(self) -> dict:
        return self.data["graphs"]

    def path(self, name: str) -> Path:
        return self.root / name


def read_manifest(root: str | Path) -> Manifest:
    root = Path(root)
    path = root / MANIFEST_NAME
    if not path.is_file():
        raise BundleError(f"{root} is not a kinrt bundle: {MANIFEST_NAME} is missing (make one with `kinrt-edge export CKPT -o {root}`)")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise BundleError(f"{path} is not valid JSON ({err}); re-export the bundle") from None
    if not isinstance(data, dict) or data.get("kind") != KIND:
        raise BundleError(f"{path} is not a kinrt bundle manifest (kind != {KIND!r})")
    if data.get("format_version") != BUNDLE_VERSION:
        raise BundleError(
            f"{path}: bundle format version {data.get('format_version')!r}, this kinrt-edge reads version {BUNDLE_VERSION}; "
            "re-export the checkpoint with this kinrt-edge"
        )
    for key in ("config", "graphs", "files", "joint_names", "camera_names", "norm_stats", "steps"):
        if key not in data:
            raise BundleError(f"{path} lacks {key!r}; re-export the bundle")
    return Manifest(root=root, data=data)


def verify_files(manifest: Manifest) -> None:
    """Every file the manifest lists exists with its recorded size and sha256; every graph file is listed."""
    files = manifest.data["files"]
    graph_files = [manifest.graphs["prefix"]["file"], *(g["file"] for g in manifest.graphs["experts"])]
    for name in graph_files:
        if name not in files:
            raise BundleError(f"{manifest.root}: graph {name} is not listed in {MANIFEST_NAME}'s files; re-export the bundle")
    for name, meta in files.items():
        path = manifest.path(name)
        if not path.is_file():
            raise BundleError(f"{path}: file missing from the bundle; re-export or copy the whole bundle folder again")
        size = path.stat().st_size
        if size != meta["bytes"]:
            raise BundleError(f"{path}: {size} bytes, the manifest expects {meta['bytes']} (truncated or altered); re-copy the bundle")
        if sha256_file(path) != meta["sha256"]:
            raise BundleError(f"{path}: sha256 does not match the manifest (file altered or corrupted); re-copy the bundle")


def load_bundle(root: str | Path, verify: bool = True) -> Manifest:
    manifest = read_manifest(root)
    if verify:
        verify_files(manifest)
    return manifest
