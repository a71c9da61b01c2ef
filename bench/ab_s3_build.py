"""A/B two checkouts of conedata on a build from S3 (SeaweedFS on loopback), runs interleaved.

    git worktree add /tmp/old <commit>
    python bench/ab_s3_build.py --rounds 3 --count 3000 new=. old=/tmp/old

One SeaweedFS server and one uploaded store for all runs; each round builds the store once per
tree, in turn, and prints wall and CPU seconds (the build's process tree and the S3 server's).
Interleaving pairs each run with the other tree's seconds before it: this machine's speed drifts
more from minute to minute than most changes differ. Not part of `make bench` (a tool for a
change, not a figure of the release).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
from pathlib import Path

from bench_build import FLAGS, cached_store, run, s3_server_pids, settle, tree_cpu

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT)]

# Runs a tree's cli.py with that tree's conedata first on the path.
ENTRY = "import sys; sys.path.insert(0, sys.argv.pop(1)); import cli; cli.main()"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("trees", nargs="+", help="label=path of a checkout")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--count", type=int, default=3000)
    args = ap.parse_args()
    trees = dict(t.split("=", 1) for t in args.trees)
    from conedata.pool import bounded_map
    from conedata.storage import s3_client
    from conedata.storage.loopback import CREDENTIALS, seaweedfs

    root = cached_store(args.count)
    env = {**os.environ, **CREDENTIALS}
    os.environ.update(CREDENTIALS)
    out = Path(f"/tmp/conedata-ab-s3-out-{args.count}")
    walls: dict[str, list[float]] = {label: [] for label in trees}
    with seaweedfs() as endpoint:
        client = s3_client(endpoint)
        client.create_bucket(Bucket="bench")
        keys = [f"{d}/{n}" for d in ("cone_img", "annotations") for n in sorted(os.listdir(root / d))]
        list(bounded_map(lambda k: client.put_object(Bucket="bench", Key=f"ds/{k}",
                                                     Body=(root / k).read_bytes()), keys, 32))
        weed = s3_server_pids(endpoint)
        for _ in range(args.rounds):
            for label, tree in trees.items():
                settle(out)
                before = tree_cpu(weed)
                cmd = [sys.executable, "-c", ENTRY, str(Path(tree).resolve())]
                wall, _, cpu = run([*cmd, "build", "--store", "s3://bench/ds", "--endpoint-url",
                                    endpoint, "--out", str(out), *FLAGS], env=env, sample=False)
                walls[label].append(wall)
                print(f"  {label}: build {wall:.2f} s wall, {cpu:.2f} s CPU; S3 server "
                      f"{tree_cpu(weed) - before:.2f} s CPU", flush=True)
    shutil.rmtree(out, ignore_errors=True)
    base = statistics.median(next(iter(walls.values())))
    for label, ws in walls.items():
        m = statistics.median(ws)
        print(f"{label}: median {m:.2f} s wall ({', '.join(f'{w:.2f}' for w in ws)}), "
              f"{m / base:.3f}x the first tree")


if __name__ == "__main__":
    main()
