"""Deterministic files: zip entries with fixed dates and modes, the release zip, sha256 of a file."""

from __future__ import annotations

import hashlib
import shutil
import zipfile
from collections.abc import Sequence
from pathlib import Path

ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def zipinfo(name: str, compress: int, level: int | None = None) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, ZIP_DATE)
    info.compress_type = compress
    # What ZipFile.open and writestr compress at (None: zlib's 6); public only from Python 3.13.
    info._compresslevel = level  # type: ignore[attr-defined]
    info.external_attr = 0o644 << 16
    info.create_system = 3
    return info


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()

def write_zip(root: Path, target: Path, files: Sequence[str]) -> None:
    """A deterministic zip: sorted names, fixed dates and modes; images stored, text deflated.
    Written in place: the build writes it under a temporary name and renames it."""
    with zipfile.ZipFile(target, "w") as zf:
        for rel in sorted(files):
            stored = rel.endswith((".jpg", ".png", ".npz"))
            info = zipinfo(rel, zipfile.ZIP_STORED if stored else zipfile.ZIP_DEFLATED)
            with open(root / rel, "rb") as src, zf.open(info, "w", force_zip64=True) as dst:
                shutil.copyfileobj(src, dst, 1 << 20)
