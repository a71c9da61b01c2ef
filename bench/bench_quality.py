"""Bounded load run of the quality loop: 20 labelers and 2 reviewers on 2 server processes,
with gold and overlap on.

For --seconds (a minute), on a folder store and then on the real SeaweedFS S3 server, labelers
loop claim -> image -> save (a returned crop is saved on its ETag, as the label page does), and
reviewers loop over crops not reviewed yet, accepting most and returning one in five with a note.
The server runs with `--overlap 0.2 --gold-rate 0.1` on a store with some crops labelled already
and gold crops in and out of the overlap set (loadgen.seed_quality). Then the store is checked:
every acknowledged save and review is the current file or kept in history/, second/ or
gold-answers/, every replaced revision is in history/, no crop was held by two labelers at once
and none handed out more than its tasks need (loadgen.task_check), no returned crop went to
anyone but its labeler, every JSON is valid. Prints requests/s and p50/p95 per route, and the
counts.

    python bench/bench_quality.py [--labelers 20] [--reviewers 2] [--seconds 60] [--crops 5000]
                                  [--stores local,s3] [--think 0.2]
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from collections import Counter, defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

sys.path[:0] = [str(Path(__file__).resolve().parent)]

from appserver import Served, arguments, over_stores  # noqa: E402
from loadgen import (  # noqa: E402
    QUALITY_SERVE,
    Job,
    Labeling,
    Person,
    by_route,
    labelers,
    print_routes,
    refused,
    run,
    seed_quality,
    task_check,
)

from conedata import layout  # noqa: E402
from conedata.schema import SchemaError, parse_annotation  # noqa: E402
from conedata.storage import Store, md5_etag  # noqa: E402


def review(p: Person, stop_at: float, seed: int) -> None:
    """Loop over crops not reviewed yet: accept most, return one in five with a note."""
    rng = random.Random(seed)
    while time.monotonic() < stop_at:
        status, data = p.call("GET /api/annotations", "GET",
                              "/api/annotations?review=none&status=labeled&limit=20")
        items = json.loads(data)["items"] if status == 200 else []
        rng.shuffle(items)  # two reviewers: not always the same crop first
        if not items:
            time.sleep(0.2)
        for item in items[:5]:
            if time.monotonic() >= stop_at:
                break
            state = "returned" if rng.random() < 0.2 else "accepted"
            body = {"state": state, "note": "bench: move base_left" if state == "returned" else None}
            status, data = p.call("POST /api/reviews", "POST", f"/api/reviews/{item['image']}",
                                  body, {"If-Match": f'"{item["etag"]}"'})
            p.statuses[f"review {status}"] += 1  # 412: saved or reviewed since listed
            if status == 200:
                p.reviews.append((item["image"], state, json.loads(data)["etag"]))
            time.sleep(0.05)


def people(args: argparse.Namespace) -> list[Job]:
    how = Labeling(think=args.think, reject=0.0, wait_when_empty=True)
    return labelers(args.labelers, how, "lab") + [
        Job(f"rev{i}", review, (1000 + i,)) for i in range(args.reviewers)]


def print_times(kind: str, results: list[dict[str, Any]], wall: float) -> None:
    routes = by_route(results)
    total = sum(len(v) for v in routes.values())
    print(f"\n[{kind}] {wall:.1f} s, {total} requests, {total / wall:.0f} req/s")
    print_routes(routes, wall, "n rate p50 p95")
    print(f"  refused (expected under races): {refused(results) or 'none'}")


def verify(store: Store, results: list[dict[str, Any]]) -> bool:
    keys = list(store.list(layout.ANNOTATIONS))
    hist = list(store.list(layout.HISTORY))
    elsewhere = list(store.list(layout.SECOND)) + list(store.list(layout.GOLD_ANSWERS))
    invalid = 0
    seen: dict[str, set[str]] = defaultdict(set)  # crop -> ETags of every version kept
    revisions: dict[str, set[int]] = defaultdict(set)
    current: dict[str, int] = {}

    def read(key: str) -> tuple[str, bytes]:
        return key, store.get(key)[0]

    with ThreadPoolExecutor(32) as pool:
        for key, data in pool.map(read, keys + hist + elsewhere):
            if key.startswith(layout.ANNOTATIONS):
                name = layout.annotation_name(key) or ""
            elif key.startswith(layout.SECOND):
                name = layout.json_name(layout.SECOND, key) or ""
            elif key.startswith(layout.GOLD_ANSWERS):
                name = key[len(layout.GOLD_ANSWERS):].split("/", 1)[0]
            else:
                name = key[len(layout.HISTORY):].split("/", 1)[0]
            seen[name].add(md5_etag(data))
            try:
                ann = parse_annotation(data)
            except SchemaError:
                invalid += 1
                continue
            if key.startswith(layout.ANNOTATIONS):
                current[name] = ann.revision
            elif key.startswith(layout.HISTORY):
                revisions[name].add(ann.revision)
    lost_saves = sum(1 for r in results for img, etag in r["saved"]
                     if etag not in seen[layout.crop_name(img)])
    lost_reviews = sum(1 for r in results for img, _, etag in r["reviews"]
                       if etag not in seen[layout.crop_name(img)])
    gaps = sum(1 for name, rev in current.items()
               if not set(range(1, rev)) <= revisions[name])
    tasks = task_check(results)
    misrouted = sum(1 for r in results for _, owner in r["returned"] if owner != r["who"])
    saves = sum(len(r["saved"]) for r in results)
    states = Counter(state for r in results for _, state, _ in r["reviews"])
    back = sum(len(r["returned"]) for r in results)
    ok = not (invalid or lost_saves or lost_reviews or gaps or tasks.held_by_two or tasks.surplus
              or misrouted)
    print(f"  acknowledged: {saves} saves, {states['accepted']} accepts, {states['returned']} "
          f"returns; returned crops handed back to their labeler: {back}")
    print(f"  store: {len(keys)} annotations, {len(hist)} kept versions in history/; lost saves "
          f"{lost_saves}, lost reviews {lost_reviews}, crops missing a replaced revision {gaps}, "
          f"invalid JSON {invalid}, returned crops handed to another labeler {misrouted}; "
          f"{len(elsewhere)} second labelings and gold answers")
    print(f"  tasks: {tasks.line()}: {'OK' if ok else 'FAILED'}")
    if tasks.held_by_two or tasks.surplus:
        print(f"    held at once: {tasks.held_by_two[:5]}; beyond need: {tasks.surplus[:5]}")
    return ok


def bench(srv: Served, args: argparse.Namespace) -> bool:
    results, wall, _ = run(srv.url, people(args), args.seconds)
    print_times(srv.kind, results, wall)
    return verify(srv.store, results)


def main() -> int:
    p = arguments(__doc__ or "", labelers=20, seconds=60, crops=5000)
    p.add_argument("--reviewers", type=int, default=2)
    p.add_argument("--think", type=float, default=0.2)
    args = p.parse_args()
    print(f"{args.labelers} labelers + {args.reviewers} reviewers, 2 server processes, "
          f"{args.seconds:g} s per store, {args.crops} crops")
    return over_stores(args, bench, extra=QUALITY_SERVE, seed=seed_quality)


if __name__ == "__main__":
    sys.exit(main())
