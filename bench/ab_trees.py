"""A/B two checkouts of conedata on the build bench, in adjacent floor/build pairs.

    git worktree add /tmp/old <commit>
    python bench/ab_trees.py --rounds 4 new=. old=/tmp/old

Each round runs, for each tree in turn, the strict floor and then that tree's `conedata build`
of the cached 25k store, each on a settled disk with the store in the page cache, so every build
is paired with a floor run seconds before it. This machine's speed drifts by a sixth from minute
to minute: trees compared in separate bench runs differ by more than most changes do. Not part of
`make bench` (a tool for a change, not a figure of the release).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from bench_build import FLAGS, cached_store, floor, run, settle, warm

# Runs a tree's cli.py with that tree's conedata first on the path.
ENTRY = "import sys; sys.path.insert(0, sys.argv.pop(1)); import cli; cli.main()"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("trees", nargs="+", help="label=path of a checkout")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--count", type=int, default=25000)
    args = ap.parse_args()
    trees = dict(t.split("=", 1) for t in args.trees)
    root = cached_store(args.count)
    out = Path(f"/tmp/conedata-bench-out-{args.count}")
    floor_out = Path(f"/tmp/conedata-bench-floor-{args.count}")
    ratios: dict[str, list[float]] = {label: [] for label in trees}
    for _ in range(args.rounds):
        for label, tree in trees.items():
            settle(out, floor_out)
            warm(root)
            f, _ = floor(root, floor_out)
            settle(floor_out)
            cmd = [sys.executable, "-c", ENTRY, str(Path(tree).resolve())]
            b, _, _ = run([*cmd, "build", "--store", str(root), "--out", str(out), *FLAGS],
                          sample=False)
            ratios[label].append(b / f)
            print(f"  {label}: floor {f:.2f} s, build {b:.2f} s, ratio {b / f:.3f}", flush=True)
    settle(out, floor_out)
    for label, rs in ratios.items():
        print(f"{label}: median ratio {statistics.median(rs):.3f} ("
              + ", ".join(f"{r:.3f}" for r in rs) + ")")


if __name__ == "__main__":
    main()
