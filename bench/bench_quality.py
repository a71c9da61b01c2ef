"""Bounded load run of the quality loop: 20 labelers and 2 reviewers on 2 server processes.

For --seconds (a minute), on a folder store and then on the real SeaweedFS S3 server, labelers
loop claim -> image -> save (a returned crop is saved on its ETag, as the label page does), and
reviewers loop over crops not reviewed yet, accepting most and returning one in five with a note.
Then the store is checked: every acknowledged save and review is the current file or kept in
history/, every replaced revision is in history/, no crop was held by two labelers at once (a
first hand-out to two labelers, or a returned crop handed to anyone but its labeler), every JSON
is valid. Prints requests/s and p50/p95 per route, and the counts.

    python bench/bench_quality.py [--labelers 20] [--reviewers 2] [--seconds 60] [--crops 5000]
                                  [--stores local,s3] [--think 0.2]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import random
import shutil
import statistics
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

sys.path[:0] = [str(Path(__file__).resolve().parent)]

from bench_app import Client, pct, points, seed_local, seed_s3, server  # noqa: E402

from conedata import layout  # noqa: E402
from conedata.schema import SchemaError, parse_annotation  # noqa: E402
from conedata.storage import Store, md5_etag  # noqa: E402


def _session(url: str, me: str) -> Client:
    c = Client(url)
    c.token = json.loads(c.request("GET", "/api/session")[1])["csrf_token"]
    c.token = json.loads(c.request("POST", "/api/session", {"labeler": me})[1])["csrf_token"]
    return c


def labeler(url: str, idx: int, stop_at: float, think: float) -> dict[str, Any]:
    me = f"lab{idx:02d}"
    rng = random.Random(idx)
    c = _session(url, me)
    times: dict[str, list[float]] = defaultdict(list)
    errors: Counter[str] = Counter()
    first: list[str] = []  # crops handed out for a first labeling
    returned: list[tuple[str, str]] = []  # (crop, its labeler) of returned crops handed to me
    acked: list[tuple[str, str]] = []  # (crop, ETag) of acknowledged saves
    while time.monotonic() < stop_at:
        t0 = time.perf_counter()
        status, data, _ = c.request("POST", "/api/next", {})
        times["POST /api/next"].append(time.perf_counter() - t0)
        if status == 204:
            time.sleep(0.2)
            continue
        if status != 200:
            errors[f"next {status}"] += 1
            continue
        crop = json.loads(data)
        if "returned" in crop:
            returned.append((crop["image"], crop["annotation"]["labeler"]))
        else:
            first.append(crop["image"])
        t0 = time.perf_counter()
        status, _, _ = c.request("GET", crop["url"])
        times["GET /api/images"].append(time.perf_counter() - t0)
        if think:
            time.sleep(think)
        body = {"status": "labeled", "keypoints": points(crop["width"], crop["height"], rng),
                "visibility": [2] * 6, "color": crop.get("color") or "unknown_cone"}
        cond = {"If-Match": f'"{crop["etag"]}"'} if crop.get("etag") else {"If-None-Match": "*"}
        t0 = time.perf_counter()
        status, data, _ = c.request("PUT", f"/api/annotations/{crop['image']}", body,
                                    {**cond, "X-Labeling-Seconds": "3"})
        times["PUT /api/annotations"].append(time.perf_counter() - t0)
        if status in (200, 201):
            acked.append((crop["image"], json.loads(data)["etag"]))
        else:
            errors[f"save {status}"] += 1
    return {"who": me, "times": dict(times), "errors": dict(errors), "first": first,
            "returned": returned, "acked": acked, "reviews": []}


def reviewer(url: str, idx: int, stop_at: float) -> dict[str, Any]:
    me = f"rev{idx}"
    rng = random.Random(1000 + idx)
    c = _session(url, me)
    times: dict[str, list[float]] = defaultdict(list)
    errors: Counter[str] = Counter()
    reviews: list[tuple[str, str, str]] = []  # (crop, state, new ETag)
    while time.monotonic() < stop_at:
        t0 = time.perf_counter()
        status, data, _ = c.request("GET", "/api/annotations?review=none&status=labeled&limit=20")
        times["GET /api/annotations"].append(time.perf_counter() - t0)
        items = json.loads(data)["items"] if status == 200 else []
        rng.shuffle(items)  # two reviewers: not always the same crop first
        if not items:
            time.sleep(0.2)
        for item in items[:5]:
            if time.monotonic() >= stop_at:
                break
            state = "returned" if rng.random() < 0.2 else "accepted"
            body = {"state": state, "note": "bench: move base_left" if state == "returned" else None}
            t0 = time.perf_counter()
            status, data, _ = c.request("POST", f"/api/reviews/{item['image']}", body,
                                        {"If-Match": f'"{item["etag"]}"'})
            times["POST /api/reviews"].append(time.perf_counter() - t0)
            if status == 200:
                reviews.append((item["image"], state, json.loads(data)["etag"]))
            else:
                errors[f"review {status}"] += 1  # 412: saved or reviewed since listed
            time.sleep(0.05)
    return {"who": me, "times": dict(times), "errors": dict(errors), "first": [], "returned": [],
            "acked": [], "reviews": reviews}


def _group(args: tuple[str, list[tuple[str, int]], float, float]) -> list[dict[str, Any]]:
    url, people, stop_at, think = args
    out: list[dict[str, Any]] = []
    lock = threading.Lock()

    def one(kind: str, i: int) -> None:
        r = labeler(url, i, stop_at, think) if kind == "lab" else reviewer(url, i, stop_at)
        with lock:
            out.append(r)

    threads = [threading.Thread(target=one, args=p) for p in people]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def run(url: str, args: argparse.Namespace) -> tuple[list[dict[str, Any]], float]:
    people = [("lab", i) for i in range(args.labelers)] + [("rev", i) for i in range(args.reviewers)]
    stop_at = time.monotonic() + args.seconds
    t0 = time.monotonic()
    with mp.get_context("spawn").Pool(2) as pool:  # the clients' Python on two GILs
        groups = pool.map(_group, [(url, people[i::2], stop_at, args.think) for i in range(2)])
    return [r for g in groups for r in g], time.monotonic() - t0


def print_times(kind: str, results: list[dict[str, Any]], wall: float) -> None:
    by_route: dict[str, list[float]] = defaultdict(list)
    for r in results:
        for route, ts in r["times"].items():
            by_route[route] += ts
    total = sum(len(v) for v in by_route.values())
    print(f"\n[{kind}] {wall:.1f} s, {total} requests, {total / wall:.0f} req/s")
    print(f"  {'route':<24}{'n':>7}{'req/s':>8}{'p50 ms':>9}{'p95 ms':>9}")
    for route, ts in sorted(by_route.items()):
        print(f"  {route:<24}{len(ts):>7}{len(ts) / wall:>8.0f}"
              f"{statistics.median(ts) * 1000:>9.1f}{pct(ts, 0.95):>9.1f}")
    errors: Counter[str] = Counter()
    for r in results:
        errors.update(r["errors"])
    print(f"  refused (expected under races): {dict(errors) or 'none'}")


def verify(store: Store, results: list[dict[str, Any]]) -> bool:
    keys = list(store.list(layout.ANNOTATIONS))
    hist = list(store.list(layout.HISTORY))
    invalid = 0
    seen: dict[str, set[str]] = defaultdict(set)  # crop -> ETags of every version kept
    revisions: dict[str, set[int]] = defaultdict(set)
    current: dict[str, int] = {}

    def read(key: str) -> tuple[str, bytes]:
        return key, store.get(key)[0]

    with ThreadPoolExecutor(32) as pool:
        for key, data in pool.map(read, keys + hist):
            if key.startswith(layout.ANNOTATIONS):
                name = layout.annotation_name(key) or ""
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
            else:
                revisions[name].add(ann.revision)
    lost_saves = sum(1 for r in results for img, etag in r["acked"]
                     if etag not in seen[layout.crop_name(img)])
    lost_reviews = sum(1 for r in results for img, _, etag in r["reviews"]
                       if etag not in seen[layout.crop_name(img)])
    gaps = sum(1 for name, rev in current.items()
               if not set(range(1, rev)) <= revisions[name])
    firsts: dict[str, set[str]] = defaultdict(set)
    for r in results:
        for img in r["first"]:
            firsts[img].add(r["who"])
    shared = sum(1 for who in firsts.values() if len(who) > 1)
    misrouted = sum(1 for r in results for _, owner in r["returned"] if owner != r["who"])
    saves = sum(len(r["acked"]) for r in results)
    states = Counter(state for r in results for _, state, _ in r["reviews"])
    back = sum(len(r["returned"]) for r in results)
    ok = not (invalid or lost_saves or lost_reviews or gaps or shared or misrouted)
    print(f"  acknowledged: {saves} saves, {states['accepted']} accepts, {states['returned']} "
          f"returns; returned crops handed back to their labeler: {back}")
    print(f"  store: {len(keys)} annotations, {len(hist)} kept versions in history/; lost saves "
          f"{lost_saves}, lost reviews {lost_reviews}, crops missing a replaced revision {gaps}, "
          f"invalid JSON {invalid}, crops held by two labelers {shared}, returned crops handed to "
          f"another labeler {misrouted}: {'OK' if ok else 'FAILED'}")
    return ok


def bench(kind: str, args: argparse.Namespace) -> bool:
    tmp = Path(tempfile.mkdtemp(prefix="bench-quality-"))
    try:
        if kind == "local":
            store: Store = seed_local(tmp / "store", args.crops)
            with server(str(tmp / "store"), None, 2, None) as (url, _):
                results, wall = run(url, args)
            print_times(kind, results, wall)
            return verify(store, results)
        from s3servers import seaweedfs

        with seaweedfs() as endpoint:
            store, url_s3 = seed_s3(endpoint, args.crops)
            with server(url_s3, endpoint, 2, None) as (url, _):
                results, wall = run(url, args)
            print_times(kind, results, wall)
            return verify(store, results)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--labelers", type=int, default=20)
    p.add_argument("--reviewers", type=int, default=2)
    p.add_argument("--seconds", type=float, default=60)
    p.add_argument("--crops", type=int, default=5000)
    p.add_argument("--think", type=float, default=0.2)
    p.add_argument("--stores", default="local,s3")
    args = p.parse_args()
    from s3servers import CREDENTIALS

    os.environ.update(CREDENTIALS)
    print(f"{args.labelers} labelers + {args.reviewers} reviewers, 2 server processes, "
          f"{args.seconds:g} s per store, {args.crops} crops")
    ok = all([bench(kind, args) for kind in args.stores.split(",")])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
