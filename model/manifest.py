"""The export manifest: which files a preset's model dir holds, their sha256, and what they came from.

Torch-free (stdlib + safetensors' numpy reader): the export writes it, the service verifies a model dir at startup,
and neither reaches into the other's package for it.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from safetensors import safe_open

MANIFEST = "manifest.json"
MANIFEST_VERSION = "1"


class IntegrityError(RuntimeError):
    """A model dir does not match its manifest: a file is missing, truncated or altered."""

    def __init__(self, path: Path, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = path


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def file_entry(path: Path) -> dict[str, Any]:
    """What the manifest records of one file."""
    return {"sha256": sha256_file(path), "bytes": path.stat().st_size}


def checkpoint_preset(checkpoint: str | Path) -> str:
    """The preset name stored in a checkpoint's safetensors metadata (read without torch)."""
    with safe_open(str(checkpoint), framework="numpy") as f:
        meta = f.metadata() or {}
    if "config" not in meta:
        raise ValueError(f"{checkpoint}: checkpoint metadata has no 'config'")
    return json.loads(meta["config"])["preset"]


def write_manifest(preset_dir: Path, manifest: dict[str, Any]) -> Path:
    """Write preset_dir/manifest.json with a `files` entry for every file named in manifest['files']."""
    files = {name: file_entry(preset_dir / name) for name in manifest["files"]}
    path = preset_dir / MANIFEST
    path.write_text(
        json.dumps({"manifest_version": MANIFEST_VERSION, **manifest, "files": files}, indent=2, sort_keys=True) + "\n"
    )
    return path


def read_manifest(preset_dir: str | Path) -> dict[str, Any]:
    """The parsed manifest of a preset dir; IntegrityError when it is missing or not JSON."""
    path = Path(preset_dir) / MANIFEST
    if not path.is_file():
        raise IntegrityError(path, "manifest missing: re-run plans-export")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise IntegrityError(path, f"manifest is not valid JSON ({e})") from e
    if not isinstance(manifest.get("files"), dict):
        raise IntegrityError(path, "manifest has no 'files' table")
    return manifest


def verify(preset_dir: str | Path) -> dict[str, Any]:
    """Check every file the manifest lists (present, same size, same sha256); returns the manifest."""
    preset_dir = Path(preset_dir)
    manifest = read_manifest(preset_dir)
    for name, entry in manifest["files"].items():
        path = preset_dir / name
        if not path.is_file():
            raise IntegrityError(path, "listed in the manifest but missing")
        size = path.stat().st_size
        if size != entry["bytes"]:
            raise IntegrityError(path, f"{size} bytes, the manifest says {entry['bytes']} (truncated or replaced)")
        if sha256_file(path) != entry["sha256"]:
            raise IntegrityError(path, "sha256 differs from the manifest (file altered)")
    return manifest


def is_current(out_dir: str | Path, checkpoint: str | Path) -> bool:
    """True when out_dir/<preset>/ holds an intact export of exactly this checkpoint (else re-export)."""
    preset_dir = Path(out_dir) / checkpoint_preset(checkpoint)
    try:
        manifest = verify(preset_dir)
    except IntegrityError:
        return False
    return manifest.get("checkpoint_sha256") == sha256_file(checkpoint)
