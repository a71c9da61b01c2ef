"""Benchmark the claim queue's `next` at the first and at the last crops of a large store (issue 28
item 1), in the process itself (no HTTP: the queue's own cost), on a folder and on SeaweedFS.

Two stores of --crops crops: "first", nothing labelled; "last", all labelled but --left crops
scattered evenly through the store, --held of those claimed by other labelers. A fresh process
of each tree makes a ClaimQueue as a served worker does (shuffled blocks), reads every name and
puts its cursor past the last one (as a process that has served a while), takes one claim untimed
(its cold start: the listings), then times --nexts claims, each for another labeler, and deletes
its claims again so every round sees the same store. Rounds interleave the trees (--tree: an
older checkout as A, this one as B) and print each one's median and p95 per claim, and the
ratio last / first.

    python bench/bench_next.py [--crops 20000] [--left 400] [--held 200] [--nexts 100]
                               [--rounds 2] [--stores local,s3] [--tree DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from app.claims import Claim
from conedata import layout
from conedata.pool import bounded_map
from conedata.storage import Store, open_store
from conedata.storage.s3 import s3_client


def seed(store: Store, crops: int, left: int, held: int, labelled: bool) -> None:
    names = [f"crop_{i:06d}.jpg" for i in range(crops)]
    step = max(crops // max(left, 1), 1)
    free = set(names[::step][:left])
    puts = [(layout.image_key(n), b"x") for n in names]
    if labelled:
        puts += [(layout.annotation_key(n), b"{}") for n in names if n not in free]
        now = time.time()
        puts += [(layout.claim_key(n), Claim(n, f"other{i}", now, now + 86400).to_json())
                 for i, n in enumerate(sorted(free)[:held])]
    for _ in bounded_map(lambda kv: store.put(kv[0], kv[1], durable=False), puts, 32):
        pass


def measure(url: str, endpoint: str | None, nexts: int) -> dict[str, Any]:
    """One fresh queue: the cold first claim, then `nexts` claims timed (ms); claims removed."""
    from app.claims import ClaimQueue

    store = open_store(url, endpoint_url=endpoint) if endpoint else open_store(url)
    q = ClaimQueue(store, shuffle=True)
    t0 = time.perf_counter()
    # As a process that has served a while: every name read, the cursor past the last one (the
    # crops left then lie behind it: released, expired, skipped elsewhere).
    while q.cursor.more():
        pass
    q.cursor.pos = len(q.cursor.names)
    made = [q.next("cold")]
    cold = (time.perf_counter() - t0) * 1000
    times = []
    for i in range(nexts):
        t0 = time.perf_counter()
        made.append(q.next(f"lab{i}"))
        times.append((time.perf_counter() - t0) * 1000)
    for c in made:
        if c is not None:
            store.delete(layout.claim_key(c.name))
    return {"cold": cold, "times": times, "none": sum(c is None for c in made)}


def run_tree(tree: str | None, url: str, endpoint: str | None, nexts: int) -> dict[str, Any]:
    env = dict(os.environ)
    if tree:
        env["PYTHONPATH"] = str(Path(tree).resolve())
    out = subprocess.run([sys.executable, __file__, "--measure", url, "--endpoint", endpoint or "",
                          "--nexts", str(nexts)], env=env, capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def p95(xs: list[float]) -> float:
    return sorted(xs)[max(int(len(xs) * 0.95) - 1, 0)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--crops", type=int, default=20000)
    p.add_argument("--left", type=int, default=400)
    p.add_argument("--held", type=int, default=200)
    p.add_argument("--nexts", type=int, default=100)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--stores", default="local,s3")
    p.add_argument("--tree", default=None, help="an older checkout to compare with (A)")
    p.add_argument("--measure", default=None, help=argparse.SUPPRESS)
    p.add_argument("--endpoint", default="", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.measure:
        print(json.dumps(measure(args.measure, args.endpoint or None, args.nexts)))
        return 0
    from conedata.storage.loopback import CREDENTIALS, seaweedfs

    os.environ.update(CREDENTIALS)
    print(f"load average {os.getloadavg()[0]:.1f}; {args.crops} crops, last: {args.left} left, "
          f"{args.held} of them held by others; {args.nexts} claims per measure")
    trees = [("A " + args.tree, args.tree), ("B this", None)] if args.tree else [("this", None)]
    with ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench-next-")))
        for kind in args.stores.split(","):
            urls: dict[str, tuple[str, str | None]] = {}
            endpoint = stack.enter_context(seaweedfs()) if kind == "s3" else None
            for state in ("first", "last"):
                if kind == "s3":
                    bucket = f"next-{state}-{int(time.time())}"
                    s3_client(endpoint).create_bucket(Bucket=bucket)
                    url = f"s3://{bucket}/ds"
                else:
                    url = str(tmp / f"{kind}-{state}")
                    Path(url).mkdir()
                store = open_store(url, endpoint_url=endpoint) if endpoint else open_store(url)
                t0 = time.monotonic()
                seed(store, args.crops, args.left, args.held, state == "last")
                print(f"[{kind}] seeded {state} in {time.monotonic() - t0:.0f} s")
                urls[state] = (url, endpoint)
            got: dict[tuple[str, str], list[dict[str, Any]]] = {}
            for r in range(args.rounds):
                for label, tree in (trees if r % 2 == 0 else trees[::-1]):
                    for state in ("first", "last"):
                        got.setdefault((label, state), []).append(
                            run_tree(tree, *urls[state], args.nexts))
            for label, _ in trees:
                med = {}
                for state in ("first", "last"):
                    runs = got[(label, state)]
                    times = [t for m in runs for t in m["times"]]
                    med[state] = statistics.median(times)
                    print(f"[{kind}] {label:28s} {state:5s}: next median {med[state]:6.2f} ms, "
                          f"p95 {p95(times):6.2f} ms, cold first {statistics.median(m['cold'] for m in runs):7.1f} ms, "
                          f"none {sum(m['none'] for m in runs)}")
                print(f"[{kind}] {label:28s} last/first median {med['last'] / med['first']:.2f}")
    print(f"load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
