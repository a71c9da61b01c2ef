"""Load and faults: 50 labelers on `conedata serve` (2 workers) while the server and the store
are made to fail, on a folder store and on SeaweedFS.

During each run one gunicorn worker is killed with SIGKILL (gunicorn starts another); on
SeaweedFS the S3 server is also frozen (SIGSTOP) for --outage seconds and then resumed. The
labelers behave like the browser's outbox: a save answered 5xx or cut off is sent again, same
body, same precondition, until it is answered. Prints requests and p95 per route, then checks
the store: lost saves (acknowledged but not stored), duplicated claims (a crop handed to two
labelers), false conflicts (a labeler's own retried save answered 412), and the claims left
behind some seconds after the load stops (on saved crops they are litter; on the others, the
claims in hand and prefetched when the load stopped, which expire).

    python bench/bench_faults.py [--labelers 50] [--seconds 30] [--crops 5000]
                                 [--stores local,s3] [--outage 10] [--settle 10]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench"), str(ROOT / "tests")]

import multiprocessing as mp  # noqa: E402

from bench_app import Client, pct, points, s3_server_pids, seed_local, seed_s3, server  # noqa: E402

from conedata.layout import ANNOTATIONS, CLAIMS  # noqa: E402
from conedata.schema import SchemaError, parse_annotation  # noqa: E402
from conedata.storage import Store  # noqa: E402

RETRY_PAUSE = 0.5
RETRYABLE = {0, 502, 503, 504}  # 0: no answer (connection refused or cut)


def _call(c: Client, times: dict[str, list[float]], route: str, method: str, path: str,
          body: Any = None, headers: dict[str, str] | None = None) -> tuple[int, bytes]:
    t0 = time.perf_counter()
    try:
        status, data, _ = c.request(method, path, body, headers)
    except OSError:  # also ConnectionError: the worker died under us
        c.sock = None
        status, data = 0, b""
    times[route].append(time.perf_counter() - t0)
    return status, data


def labeler(url: str, idx: int, stop_at: float, give_up_at: float) -> dict[str, Any]:
    """One labeler: claim, fetch, save (retried like the outbox); what happened to each."""
    me = f"fault{idx:02d}"
    rng = random.Random(idx)
    c = Client(url)
    times: dict[str, list[float]] = defaultdict(list)
    statuses: Counter[str] = Counter()
    claimed: list[str] = []
    saved: list[tuple[str, str]] = []
    conflicts: list[str] = []
    while time.monotonic() < give_up_at:
        status, data = _call(c, times, "POST /api/session", "GET", "/api/session")
        if status == 200:
            c.token = json.loads(data)["csrf_token"]
            status, data = _call(c, times, "POST /api/session", "POST", "/api/session",
                                 {"labeler": me})
            if status == 200:
                c.token = json.loads(data)["csrf_token"]
                break
        time.sleep(RETRY_PAUSE)
    while time.monotonic() < stop_at:
        status, data = _call(c, times, "POST /api/next", "POST", "/api/next", {})
        statuses[f"next {status}"] += 1
        if status == 204:
            break
        if status != 200:
            time.sleep(RETRY_PAUSE)
            continue
        crop = json.loads(data)
        claimed.append(crop["image"])
        status, _ = _call(c, times, "GET /api/images", "GET", crop["url"])
        statuses[f"image {status}"] += 1
        if rng.random() < 0.1:
            body: dict[str, Any] = {"status": "rejected", "reject_reason": "blurry"}
        else:
            body = {"status": "labeled", "keypoints": points(crop["width"], crop["height"], rng),
                    "visibility": [2] * 6, "color": crop.get("color") or "unknown_cone"}
        while True:
            status, data = _call(c, times, "PUT /api/annotations", "PUT",
                                 f"/api/annotations/{crop['image']}", body,
                                 {"If-None-Match": "*", "X-Labeling-Seconds": "3"})
            statuses[f"save {status}"] += 1
            if status not in RETRYABLE or time.monotonic() > give_up_at:
                break
            time.sleep(RETRY_PAUSE)
        if status == 201:
            saved.append((crop["image"], json.loads(data)["etag"]))
        elif status == 412:
            # A first save of a crop this labeler holds: only their own earlier attempt (one the
            # server or its S3 client retried) can be there; checked against the store below.
            conflicts.append(crop["image"])
    return {"labeler": me, "times": dict(times), "statuses": dict(statuses), "claimed": claimed,
            "saved": saved, "conflicts": conflicts}


def _group(args: tuple[str, list[int], float, float]) -> list[dict[str, Any]]:
    url, idxs, stop_at, give_up_at = args
    out: list[dict[str, Any]] = []
    lock = threading.Lock()

    def one(i: int) -> None:
        r = labeler(url, i, stop_at, give_up_at)
        with lock:
            out.append(r)

    threads = [threading.Thread(target=one, args=(i,)) for i in idxs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def workers_of(master: int) -> list[int]:
    return [int(p) for p in Path(f"/proc/{master}/task/{master}/children").read_text().split()]


def faults(master: int, s3: list[int], start: float, outage: float, log: list[str]) -> None:
    """Kill a worker 5 s in; on S3, freeze the S3 server from 12 s in for `outage` seconds."""
    time.sleep(max(0.0, start + 5 - time.monotonic()))
    victim = workers_of(master)[0]
    os.kill(victim, signal.SIGKILL)
    log.append(f"{time.monotonic() - start:.1f} s: worker {victim} killed (SIGKILL)")
    if not s3:
        return
    time.sleep(max(0.0, start + 12 - time.monotonic()))
    for pid in s3:
        os.kill(pid, signal.SIGSTOP)
    log.append(f"{time.monotonic() - start:.1f} s: SeaweedFS stopped (SIGSTOP)")
    time.sleep(outage)
    for pid in s3:
        os.kill(pid, signal.SIGCONT)
    log.append(f"{time.monotonic() - start:.1f} s: SeaweedFS resumed (SIGCONT)")


def run(kind: str, url: str, master: int, endpoint: str | None, store: Store,
        args: argparse.Namespace) -> bool:
    s3 = s3_server_pids(endpoint)
    log: list[str] = []
    with mp.get_context("spawn").Pool(2) as pool:
        # The clock starts once the labeler processes are up (spawning them takes seconds).
        pool.map(time.sleep, [0, 0])
        start = time.monotonic()
        stop_at, give_up_at = start + args.seconds, start + args.seconds + 30
        threading.Thread(target=faults, args=(master, s3, start, args.outage, log),
                         daemon=True).start()
        groups = pool.map(_group, [(url, list(range(i, args.labelers, 2)), stop_at, give_up_at)
                                   for i in range(2)])
    wall = time.monotonic() - start
    results = [r for g in groups for r in g]
    for line in log:
        print(f"  {line}")
    by_route: dict[str, list[float]] = defaultdict(list)
    for r in results:
        for route, ts in r["times"].items():
            by_route[route] += ts
    total = sum(len(v) for v in by_route.values())
    print(f"\n[{kind}] {args.labelers} labelers, {wall:.1f} s, {total} requests")
    print(f"  {'route':<24}{'n':>7}{'p50 ms':>9}{'p95 ms':>9}{'p99 ms':>10}")
    for route, ts in sorted(by_route.items()):
        print(f"  {route:<24}{len(ts):>7}{pct(ts, 0.5):>9.1f}{pct(ts, 0.95):>9.1f}"
              f"{pct(ts, 0.99):>10.1f}")
    statuses: Counter[str] = Counter()
    for r in results:
        statuses.update(r["statuses"])
    print("  answers: " + ", ".join(f"{k}: {v}" for k, v in sorted(statuses.items())))
    time.sleep(args.settle)  # the servers' housekeeping gets its chance
    return verify(store, results, args.settle)


def verify(store: Store, results: list[dict[str, Any]], settle: float) -> bool:
    acked = {img: (r["labeler"], etag) for r in results for img, etag in r["saved"]}
    handed: dict[str, set[str]] = defaultdict(set)
    for r in results:
        for img in r["claimed"]:
            handed[img].add(r["labeler"])
    stored: dict[str, str | None] = {}
    for key in store.list(ANNOTATIONS):
        try:
            stored["cone_img/" + key[len(ANNOTATIONS):-5]] = parse_annotation(
                store.get(key)[0]).labeler
        except SchemaError:
            stored["cone_img/" + key[len(ANNOTATIONS):-5]] = None
    lost = sum(1 for img in acked if img not in stored)
    changed = sum(1 for img, (who, _) in acked.items() if img in stored and stored[img] != who)
    duplicated = sum(1 for who in handed.values() if len(who) > 1)
    false = sum(1 for r in results for img in r["conflicts"] if stored.get(img) == r["labeler"])
    claims = [k[len(CLAIMS):-5] for k in store.list(CLAIMS)]
    of_saved = sum(1 for name in claims if "cone_img/" + name in stored)
    ok = not (lost or changed or duplicated or false or of_saved)
    print(f"  store: {len(stored)} annotations, {len(acked)} acknowledged saves; lost {lost}, "
          f"changed {changed}, duplicated claims {duplicated}, false conflicts {false}; "
          f"{settle:g} s after the load: {len(claims)} claims left, {of_saved} of them on saved "
          f"crops: {'OK' if ok else 'FAILED'}")
    return ok


def bench(kind: str, args: argparse.Namespace) -> bool:
    tmp = Path(tempfile.mkdtemp(prefix="bench-faults-"))
    try:
        if kind == "local":
            store: Store = seed_local(tmp / "store", args.crops)
            with server(str(tmp / "store"), None, 2, None) as (url, pid):
                return run(kind, url, pid, None, store, args)
        from s3servers import seaweedfs

        with seaweedfs() as endpoint:
            store, url_s3 = seed_s3(endpoint, args.crops)
            with server(url_s3, endpoint, 2, None) as (url, pid):
                return run(kind, url, pid, endpoint, store, args)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--labelers", type=int, default=50)
    p.add_argument("--seconds", type=float, default=30)
    p.add_argument("--crops", type=int, default=5000)
    p.add_argument("--stores", default="local,s3")
    p.add_argument("--outage", type=float, default=10)
    p.add_argument("--settle", type=float, default=10)
    args = p.parse_args()
    from s3servers import CREDENTIALS

    os.environ.update(CREDENTIALS)
    ok = all([bench(kind, args) for kind in args.stores.split(",")])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
