"""Benchmark the labeling app: N simulated labelers against gunicorn (2 workers).

Each labeler loops claim (POST /api/next) -> image (GET /api/images/...) -> save (PUT
/api/annotations/...) for a fixed time, on a store of 100,000 crops: a local folder, then the real
SeaweedFS S3 server. Each store gets a stress run (no pause at all: the server's capacity) and a
paced run (each labeler looks at a crop for --think seconds, still far faster than a person).
Prints requests/s and p50/p95/p99 per route, then checks the store: every acknowledged save is
there, no crop was handed to or labelled by two labelers, every JSON is valid. The window starts
once every labeler is logged in (bench/loadgen.py), so a short run reports real figures too.

    python bench/bench_app.py [--labelers 20] [--seconds 20] [--crops 100000] [--stores local,s3]
                              [--think 0.5] [--paced-only] [--stagger] [--windows S]
                              [--workers 2] [--threads N] [--tree DIR]
"""

from __future__ import annotations

import argparse
import os
import sys
from collections import Counter, defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

sys.path[:0] = [str(Path(__file__).resolve().parent)]

from appserver import Served, arguments, over_stores, s3_server_pids, tree_cpu  # noqa: E402
from loadgen import Labeling, by_route, labelers, pct, print_routes, refused, run  # noqa: E402

from conedata import layout  # noqa: E402
from conedata.schema import SchemaError, parse_annotation  # noqa: E402
from conedata.storage import Store  # noqa: E402

TARGET_P95_MS = {"local": 50, "s3": 100}


def report(kind: str, results: list[dict[str, Any]], wall: float, label: str) -> float:
    routes = by_route(results)
    total = sum(len(v) for v in routes.values())
    print(f"\n[{kind}] {label}: {len(results)} labelers, {wall:.1f} s, {total} requests, "
          f"{total / wall:.0f} req/s")
    worst = print_routes(routes, wall)
    errors = refused(results)
    if errors:
        print(f"  errors: {errors}")
    target = TARGET_P95_MS[kind]
    print(f"  worst p95 {worst:.1f} ms (target < {target} ms): {'OK' if worst < target else 'MISSED'}")
    return worst


def windows(results: list[dict[str, Any]], width: float) -> None:
    """p95 per route in each `width` seconds of the run (by when the request was sent)."""
    sent = [(at, route, took) for r in results for route, ats in r["sent"].items()
            for at, took in zip(ats, r["times"][route], strict=True)]
    if not sent:
        return
    start = min(at for at, _, _ in sent)
    cells: dict[tuple[int, str], list[float]] = defaultdict(list)
    for at, route, took in sent:
        cells[int((at - start) // width), route].append(took)
    routes = sorted({route for _, route in cells})
    print(f"  p95 ms per {width:g} s window: " + ", ".join(routes))
    for w in sorted({w for w, _ in cells}):
        print(f"    {w * width:5.0f}-{(w + 1) * width:<5.0f}s " + " ".join(
            f"{pct(cells[w, route], 0.95):8.1f} (n {len(cells[w, route]):5d})"
            if cells.get((w, route)) else f"{'-':>8} (n     0)" for route in routes))


def verify(store: Store, results: list[dict[str, Any]]) -> bool:
    acked = {img: (r["who"], etag) for r in results for img, etag in r["saved"]}
    acks = Counter(img for r in results for img, _ in r["saved"])
    handed: dict[str, set[str]] = defaultdict(set)
    for r in results:
        for img in r["claimed"]:
            handed[img].add(r["who"])
    keys = list(store.list(layout.ANNOTATIONS))
    invalid = 0
    wrong = 0
    missing = 0
    found = set()

    def check(key: str) -> tuple[str, str | None, str]:
        data, etag = store.get(key)
        try:
            ann = parse_annotation(data)
        except SchemaError:
            return key, None, etag
        return key, ann.labeler, etag

    with ThreadPoolExecutor(32) as pool:
        for key, who, etag in pool.map(check, keys):
            img = layout.image_key(layout.annotation_name(key) or "")
            found.add(img)
            if who is None:
                invalid += 1
            elif img in acked and (acked[img][0] != who or acked[img][1] != etag):
                wrong += 1
    missing = sum(1 for img in acked if img not in found)
    shared = sum(1 for who in handed.values() if len(who) > 1)
    twice = sum(1 for n in acks.values() if n > 1)
    # A first save refused with 412: the crop was handed out again after it was saved, and
    # that labeler's work was for nothing.
    redone = sum(r["statuses"].get("save 412", 0) for r in results)
    ok = not (invalid or wrong or missing or shared or twice or redone)
    print(f"  store: {len(keys)} annotations, {len(acked)} acknowledged saves; missing {missing}, "
          f"changed {wrong}, invalid JSON {invalid}, crops handed to two labelers {shared}, "
          f"labelled twice {twice}, handed again after saving {redone}: "
          f"{'OK' if ok else 'FAILED'}")
    return ok


def phases(kind: str, url: str, server_pid: int, endpoint: str | None,
           args: argparse.Namespace) -> list[dict[str, Any]]:
    """A stress run (no pause between requests), then a paced one (labelers look at a crop)."""
    s3 = s3_server_pids(endpoint)
    thinks = [args.think] if args.paced_only else list(dict.fromkeys([0.0, args.think]))
    return [r for think in thinks for r in phase(kind, url, [server_pid], s3, args, think)]


def phase(kind: str, url: str, server: list[int], s3: list[int], args: argparse.Namespace,
          think: float) -> list[dict[str, Any]]:
    """One run; prints where the machine's CPU went in its window, per crop saved."""
    label = "stress, no think time" if not think else f"paced, {think:g} s per crop"
    before: list[float] = []
    results, wall, client_cpu = run(url, labelers(args.labelers,
                                             Labeling(think=think, stagger=args.stagger)),
                                    args.seconds,
                                    lambda _: before.extend([tree_cpu(server), tree_cpu(s3)]))
    used = tree_cpu(server) - before[0], tree_cpu(s3) - before[1], client_cpu
    report(kind, results, wall, label)
    if args.windows:
        windows(results, args.windows)
    crops = max(sum(len(r["saved"]) for r in results), 1)
    print(f"  CPU per crop saved: server {used[0] / crops * 1e3:.2f} ms, S3 server "
          f"{used[1] / crops * 1e3:.2f} ms, load generator {used[2] / crops * 1e3:.2f} ms; "
          f"{sum(used) / wall:.2f} of {os.cpu_count()} cores busy")
    return results


def bench(srv: Served, args: argparse.Namespace) -> bool:
    return verify(srv.store, phases(srv.kind, srv.url, srv.pid, srv.endpoint, args))


def main() -> int:
    p = arguments(__doc__ or "", labelers=20, seconds=20, crops=100_000)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=None,
                   help="threads per gunicorn worker (default: what `conedata serve` picks)")
    p.add_argument("--think", type=float, default=0.5,
                   help="seconds a labeler looks at a crop in the paced run (0: stress only)")
    p.add_argument("--paced-only", action="store_true",
                   help="no stress run first: the paced run starts on the cold, freshly seeded "
                        "server and store (500 labelers taking a store down to its last crops)")
    p.add_argument("--stagger", action="store_true",
                   help="paced labelers start after a random part of --think, not all in step")
    p.add_argument("--windows", type=float, default=0,
                   help="also print each route's p95 per this many seconds of the run")
    p.add_argument("--tree", default=None,
                   help="serve the code of this checkout (an A/B against an older commit)")
    args = p.parse_args()
    return over_stores(args, bench, workers=args.workers, threads=args.threads, tree=args.tree)


if __name__ == "__main__":
    sys.exit(main())
