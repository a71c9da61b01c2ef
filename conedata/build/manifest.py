"""manifest.json: the settings, versions and conventions of a release, and the sha256 and size
of every file in it."""

from __future__ import annotations

import json
import os
import platform
import shutil
import sys
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from conedata import __version__, export
from conedata.build.chunks import INPUTS, MANIFEST_STAGE
from conedata.build.config import BuildConfig
from conedata.build.staging import STAGE_MARK
from conedata.build.summary import Summary
from conedata.schema import CONE_COLORS, SCHEMA_VERSION, TEMPLATE
from conedata.split import SPLITS


def versions() -> dict[str, str]:
    import PIL
    import pydantic

    return {"conedata": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "opencv": cv2.__version__, "pillow": PIL.__version__, "pydantic": pydantic.__version__,
            "platform": sys.platform}


def entry_text(rel: str, digest: str, size: int) -> str:
    """One line of manifest.json's "files" object, comma first (the assembler drops the first)."""
    return f',\n    {export.json_str(rel)}: {{"sha256": "{digest}", "size": {size}}}'


def _worker_dirs() -> set[str]:
    """Folders only workers write, in any format (their files are already in the staged manifest)."""
    dirs = {"legacy/cone_img", "legacy/annotations"}
    for s in SPLITS:
        dirs |= {f"native/{s}/images", f"coco/images/{s}", f"yolo/images/{s}", f"yolo/labels/{s}"}
    return dirs


def write_manifest(stage: Path, cfg: BuildConfig, summary: Summary, names: Sequence[str]) -> None:
    staged = stage / MANIFEST_STAGE
    skip = _worker_dirs()
    extra = []
    for folder, dirs, files in os.walk(stage):
        rel_dir = os.path.relpath(folder, stage)
        dirs[:] = [d for d in dirs if os.path.normpath(os.path.join(rel_dir, d)) not in skip]
        for name in files:
            rel = name if rel_dir == "." else f"{rel_dir}/{name}"
            if rel not in (MANIFEST_STAGE, STAGE_MARK):
                extra.append(rel)
    extra.sort()
    head = {
        "name": cfg.title,
        "tool": f"conedata {__version__}",
        "versions": versions(),
        "schema_version": SCHEMA_VERSION,
        "config": asdict(cfg),
        "command": cfg.command(),
        "convention": TEMPLATE.convention,
        "keypoints": list(names),
        "rotation_note": export.ROTATION_NOTE,
        "colors": list(CONE_COLORS),
        "split": {"rule": "int.from_bytes(sha256(f'{salt}:{group}')[:8], 'big') % 100",
                  "group": "the crop's source frame (its own name when unknown)",
                  "salt": cfg.salt, "ratios": list(cfg.split), "realised": summary.realised(),
                  "crops": summary.crops, "groups": summary.groups, "outputs": summary.outputs},
        "dropped": summary.dropped,
        "reviews": {"released": summary.reviews, "left_out": {
            k: v for k, v in summary.excluded.items() if k in ("returned", "not_reviewed")}},
        "inputs": {"file": INPUTS, "crops": sum(summary.crops.values()),
                   "sha256": export.sha256_file(stage / INPUTS)},
    }
    # In bytes: the staged entries are copied without decoding them (megabytes for a
    # large release).
    with open(stage / "manifest.json", "wb") as dst:
        dst.write((json.dumps(head, indent=2)[:-2] + ',\n  "files": {').encode())
        with open(staged, "rb") as src:
            first = src.read(1)  # the comma of the first entry
            if first:
                shutil.copyfileobj(src, dst, 1 << 20)
        for i, rel in enumerate(extra):
            entry = entry_text(rel, export.sha256_file(stage / rel), (stage / rel).stat().st_size)
            dst.write((entry[1:] if i == 0 and not first else entry).encode())
        dst.write(b"\n  }\n}\n")
    staged.unlink()


