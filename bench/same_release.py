"""Check that two checkouts of conedata build the same release, byte for byte.

    git worktree add /tmp/old <commit>
    python bench/same_release.py --store STORE new=. old=/tmp/old

Builds the store with each tree's `conedata build` for several configs and compares every file
(manifest.json included) and the zip. A tool for a refactor, not part of `make bench`.
"""

from __future__ import annotations

import argparse
import hashlib
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

# Runs a tree's cli.py with that tree's conedata first on the path.
ENTRY = "import sys; sys.path.insert(0, sys.argv.pop(1)); import cli; cli.main()"
KAGGLE = ["--kaggle-id", "team/cone-keypoints"]
CONFIGS = [
    ["--workers", "2"],
    ["--workers", "1", "--size", "48", "--mirror", "--crop-jitter", "0.1", "--crop-variants", "2",
     *KAGGLE, "--archive", "zip"],
    ["--workers", "2", "--keypoints", "stripe", "--formats", "native,coco,yolo,npz", "--size", "32"],
    ["--workers", "2", "--size", "0", "--formats", "native,legacy,coco", "--rotations", "0,180",
     "--augment-splits", "train,val"],
    ["--workers", "2", "--drop", "warnings", "--split", "50,30,20", "--salt", "s2", "--quality", "80",
     *KAGGLE, "--archive", "zip"],
]


def digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in root.rglob("*") if p.is_file()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("trees", nargs=2, help="label=path of a checkout")
    args = ap.parse_args()
    trees = dict(t.split("=", 1) for t in args.trees)
    work = Path(tempfile.mkdtemp(prefix="same-release-"))
    same = True
    try:
        for i, flags in enumerate(CONFIGS, 1):
            outs = {}
            for label, tree in trees.items():
                out = work / f"{label}-{i}"
                subprocess.run([sys.executable, "-c", ENTRY, str(Path(tree).resolve()), "build",
                                "--store", args.store, "--out", str(out), *flags],
                               check=True, capture_output=True)
                outs[label] = out
            (a, b) = outs.values()
            files = digests(a) == digests(b)
            zips = [o.with_name(o.name + ".zip") for o in outs.values()]
            zipped = zips[0].exists() == zips[1].exists() and (
                not zips[0].exists() or zips[0].read_bytes() == zips[1].read_bytes())
            same &= files and zipped
            print(f"config {i} ({' '.join(flags)}): {len(digests(a))} files "
                  f"{'identical' if files else 'DIFFERENT'}, zip "
                  f"{('identical' if zipped else 'DIFFERENT') if zips[0].exists() else 'none'}",
                  flush=True)
    finally:
        shutil.rmtree(work)
    if not same:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
