"""Benchmark the review list (`GET /api/annotations`, issue 28 item 4) on a store of --crops
labelled crops: a few reviewers page through it (the review page's paging: `limit`, then `after`
the last name of each page) with its filters for --seconds, while labelers save now and then (so
the index has something to refresh), against `conedata serve` (2 workers) of this checkout or of
--tree (interleaved on one seeded store: B, A, B, A). The first requests of each worker (its
cold index) are left out and printed apart. Prints p50/p95/p99 of the list.

    python bench/bench_review.py [--crops 20000] [--seconds 30] [--reviewers 4]
                                 [--stores local,s3] [--tree DIR]
"""

from __future__ import annotations

import json
import os
import random
import statistics
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

sys.path[:0] = [str(Path(__file__).resolve().parent)]

from appserver import Served, arguments, over_stores, server  # noqa: E402
from loadgen import Person  # noqa: E402

from conedata import layout  # noqa: E402
from conedata.labels import write  # noqa: E402
from conedata.pool import bounded_map  # noqa: E402
from conedata.schema import parse_annotation  # noqa: E402

QUERIES = ("", "review=none&status=labeled", "review=fixed", "warnings=1", "labeler=seed")
TARGET_P95_MS = 300


def seed_labelled(store: Any, crops: list[tuple[str, Any]]) -> None:
    """Label every crop but the last 200, as `seed`, through the one writer."""
    def one(nc: tuple[str, Any]) -> None:
        name, crop = nc
        write.create(store, name, parse_annotation({
            "schema_version": 1, "image": layout.image_key(name), "width": crop.width,
            "height": crop.height, "status": "labeled",
            "keypoints": [list(p) for p in crop.keypoints], "visibility": list(crop.visibility),
            "color": crop.color, "labeler": "seed", "source": name, "revision": 1}))

    t0 = time.monotonic()
    for _ in bounded_map(one, crops[:-200], 32):
        pass
    print(f"  seeded {len(crops) - 200} labels in {time.monotonic() - t0:.0f} s")


def percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(int(len(xs) * q), len(xs) - 1)] if xs else float("nan")


def bench(srv: Served, args: Any) -> bool:
    """This checkout's server (served), then with --tree the older one's and this one's again on
    the same store, interleaved (B, A, B, A)."""
    if not args.tree:
        return window(srv.url, srv.kind, args, "this")
    ok = window(srv.url, srv.kind, args, "B this")
    for label, tree in (("A " + args.tree, args.tree), ("B this", None), ("A " + args.tree,
                                                                           args.tree)):
        with server(srv.store.url, srv.endpoint, 2, None, tree) as (url, _):
            ok = window(url, srv.kind, args, label) and ok
    return ok


def window(base: str, kind: str, args: Any, label: str) -> bool:
    srv = SimpleNamespace(url=base, kind=kind)
    times: list[float] = []
    lock = threading.Lock()
    warm = Person(srv.url, "rita")
    warm.log_in(time.monotonic() + 60)
    t0, fast = time.monotonic(), 0
    cold: list[float] = []
    while fast < 6:  # each worker's first list reads its index: left out of the window
        warm.client.sock = None  # a new connection: either worker may answer
        t1 = time.perf_counter()
        status, _ = warm.call("list", "GET", "/api/annotations?limit=1")
        took = time.perf_counter() - t1
        if status == 0:  # no answer in the client's time: the cold index still reading
            cold.append(took)
            continue
        if status != 200:
            raise RuntimeError(f"the review list answered {status}")
        fast = fast + 1 if took < 1.0 else 0
        if took >= 1.0:
            cold.append(took)
    print(f"  warm after {time.monotonic() - t0:.0f} s; cold lists "
          + ", ".join(f"{t:.1f}" for t in cold) + " s")
    stop_at = time.monotonic() + args.seconds

    def reviewer(i: int) -> None:
        p, rng = Person(srv.url, f"rev{i}"), random.Random(i)
        p.log_in(stop_at)
        after, query = "", QUERIES[i % len(QUERIES)]
        while time.monotonic() < stop_at:
            path = f"/api/annotations?{query}&limit=120" + (f"&after={after}" if after else "")
            t1 = time.perf_counter()
            status, data = p.call("list", "GET", path)
            with lock:
                times.append(time.perf_counter() - t1)
            if status != 200:
                print(f"  GET {path}: {status}")
                return
            after = json.loads(data).get("next") or ""
            if not after or rng.random() < 0.2:
                query, after = QUERIES[rng.randrange(len(QUERIES))], ""

    def labeler() -> None:
        p = Person(srv.url, "lara")
        p.log_in(stop_at)
        while time.monotonic() < stop_at:
            status, data = p.call("next", "POST", "/api/next", {})
            if status == 200:
                got = json.loads(data)
                p.call("release", "DELETE", f"/api/claims/{got['image']}")
            time.sleep(1)

    threads = [threading.Thread(target=reviewer, args=(i,)) for i in range(args.reviewers)]
    threads.append(threading.Thread(target=labeler))
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ms = [t * 1000 for t in times]
    print(f"[{srv.kind}] {label}: review list, {args.crops} crops, load average "
          f"{os.getloadavg()[0]:.1f}: {len(ms)} pages, p50 {statistics.median(ms):.0f} ms, "
          f"p95 {percentile(ms, 0.95):.0f} ms, p99 {percentile(ms, 0.99):.0f} ms, "
          f"max {max(ms):.0f} ms (target p95 < {TARGET_P95_MS} ms)")
    return percentile(ms, 0.95) < TARGET_P95_MS


def main() -> int:
    p = arguments(__doc__, labelers=1, seconds=30, crops=20000)
    p.add_argument("--reviewers", type=int, default=4)
    p.add_argument("--tree", default=None)
    args = p.parse_args()
    return over_stores(args, bench, seed=seed_labelled)


if __name__ == "__main__":
    sys.exit(main())
