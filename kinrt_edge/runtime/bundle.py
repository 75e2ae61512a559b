"""A bundle folder on disk: found, its manifest read, every file checked against the manifest."""

from __future__ import annotations

from pathlib import Path

from kinrt_edge.core.errors import BundleError
from kinrt_edge.core.fsio import sha256_file
from kinrt_edge.core.manifest import MANIFEST_NAME, Manifest, read_manifest


def default_bundle_dir() -> Path:
    """The bundle shipped inside the package (the trained demo policy), used when no bundle is given."""
    return Path(__file__).resolve().parent.parent / "assets" / "default_bundle"


def resolve_bundle(bundle: Path | None) -> Path:
    """The given bundle folder, or the embedded default; a clear error when there is no bundle there."""
    path = Path(bundle) if bundle is not None else default_bundle_dir()
    if not (path / MANIFEST_NAME).is_file():
        what = (
            f"{path} is not a bundle (no {MANIFEST_NAME})"
            if bundle is not None
            else f"no --bundle given and the embedded default bundle is not installed ({path})"
        )
        raise BundleError(
            f"{what}; make one with `kinrt-edge init-checkpoint -o ckpt.pt` and "
            f"`kinrt-edge export ckpt.pt -o bundle`, then pass --bundle bundle"
        )
    return path


def verify_files(manifest: Manifest) -> None:
    """The folder holds exactly the files the manifest lists, each a regular file (no symlink out of the bundle) with its
    recorded size and sha256, and every graph (and a SentencePiece tokenizer's model) is among them. ONNX Runtime reads
    external data only from inside the graph's folder, so everything a graph reads is listed and hashed."""
    for name in manifest.required_files:
        if name not in manifest.files:
            raise BundleError(f"{manifest.root}: {name} is not listed in {MANIFEST_NAME}'s files; re-export the bundle")
    unlisted = sorted(p.name for p in manifest.root.iterdir() if p.name != MANIFEST_NAME and p.name not in manifest.files)
    if unlisted:
        raise BundleError(
            f"{manifest.root}: {', '.join(unlisted[:5])} not listed in {MANIFEST_NAME} (a bundle holds only the "
            "files its manifest lists and hashes); remove them or re-export the bundle"
        )
    for name, entry in manifest.files.items():
        path = manifest.path(name)
        if path.is_symlink():
            raise BundleError(f"{path} is a symlink; a bundle holds its files itself (copy the bundle with its files)")
        if not path.is_file():
            raise BundleError(f"{path}: file missing from the bundle; re-export or copy the whole bundle folder again")
        size = path.stat().st_size
        if size != entry.bytes:
            raise BundleError(f"{path}: {size} bytes, the manifest expects {entry.bytes} (truncated or altered); re-copy the bundle")
        if sha256_file(path) != entry.sha256:
            raise BundleError(f"{path}: sha256 does not match the manifest (file altered or corrupted); re-copy the bundle")


def load_bundle(root: str | Path, verify: bool = True) -> Manifest:
    manifest = read_manifest(root)
    if verify:
        verify_files(manifest)
    return manifest
