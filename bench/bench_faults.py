"""Load and faults: 50 labelers on `conedata serve` (2 workers, gold and overlap on) while the
server and the store are made to fail, on a folder store and on SeaweedFS.

During each run one gunicorn worker is killed with SIGKILL (gunicorn starts another); on
SeaweedFS the S3 server is also frozen (SIGSTOP) for --outage seconds and then resumed. The
labelers behave like the browser's outbox: a save answered 5xx or cut off is sent again, same
body, same precondition, until it is answered. The server runs with `--overlap 0.2 --gold-rate
0.1` on a store with some crops labelled already and gold crops in and out of the overlap set
(loadgen.seed_quality). Prints requests and p95 per route, then checks the store: lost saves
(acknowledged but stored nowhere: annotations/, history/, second/, gold-answers/), changed saves
(acknowledged, then replaced: nobody reviews here), crops held by two labelers at once and crops
handed out more than their tasks need (loadgen.task_check), false conflicts (a labeler's own
retried save answered 412), and the claims left behind some seconds after the load stops (on
crops with no task left they are litter; the others are the claims in hand and prefetched when
the load stopped, which expire).

    python bench/bench_faults.py [--labelers 50] [--seconds 30] [--crops 5000]
                                 [--stores local,s3] [--outage 10] [--settle 70]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
import time
from collections import Counter, defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

sys.path[:0] = [str(Path(__file__).resolve().parent)]

from appserver import Served, arguments, over_stores, s3_server_pids  # noqa: E402
from loadgen import (  # noqa: E402
    QUALITY_SERVE,
    Labeling,
    by_route,
    labelers,
    print_routes,
    run,
    seed_quality,
    task_check,
)

from app.claims.housekeeping import LEFTOVER_SECONDS  # noqa: E402
from conedata import layout  # noqa: E402
from conedata.layout import ANNOTATIONS, CLAIMS  # noqa: E402
from conedata.schema import SchemaError, parse_annotation  # noqa: E402
from conedata.storage import Store, md5_etag  # noqa: E402

# Saves are sent again (as the page's outbox does) for this long after the load stops.
GIVE_UP_SECONDS = 30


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


def run_faults(srv: Served, args: argparse.Namespace) -> bool:
    s3 = s3_server_pids(srv.endpoint)
    log: list[str] = []

    def start_faults(start: float) -> None:
        threading.Thread(target=faults, args=(srv.pid, s3, start, args.outage, log),
                         daemon=True).start()

    how = Labeling(retry_for=GIVE_UP_SECONDS)
    results, wall, _ = run(srv.url, labelers(args.labelers, how, "fault"), args.seconds, start_faults)
    for line in log:
        print(f"  {line}")
    routes = by_route(results)
    print(f"\n[{srv.kind}] {args.labelers} labelers, {wall:.1f} s, {sum(map(len, routes.values()))} "
          "requests")
    print_routes(routes, wall, "n p50 p95 p99")
    statuses: Counter[str] = Counter()
    for r in results:
        statuses.update(r["statuses"])
    print("  answers: " + ", ".join(f"{k}: {v}" for k, v in sorted(statuses.items())))
    time.sleep(args.settle)  # the servers' housekeeping gets its chance
    return verify(srv.store, results, args.settle)


def verify(store: Store, results: list[dict[str, Any]], settle: float) -> bool:
    acked = [(img, r["who"], etag) for r in results for img, etag in r["saved"]]
    where: dict[str, str] = {}  # ETag -> the prefix it is stored under
    labelers: dict[str, set[str]] = defaultdict(set)  # crop -> who stored a labeling of it
    keys = [k for prefix in (ANNOTATIONS, layout.HISTORY, layout.SECOND, layout.GOLD_ANSWERS)
            for k in store.list(prefix)]
    with ThreadPoolExecutor(32) as pool:
        for key, data in pool.map(lambda k: (k, store.get(k)[0]), keys):
            prefix = key.split("/", 1)[0] + "/"
            where[md5_etag(data)] = prefix
            if prefix != layout.HISTORY:
                rest = key[len(prefix):]
                img = "cone_img/" + (rest.split("/", 1)[0] if prefix == layout.GOLD_ANSWERS
                                     else rest[:-5])
                with contextlib.suppress(SchemaError):
                    labelers[img].add(parse_annotation(data).labeler or "")
    annotated = {"cone_img/" + k[len(ANNOTATIONS):-5] for k in keys if k.startswith(ANNOTATIONS)}
    lost = sum(1 for _, _, etag in acked if etag not in where)
    changed = sum(1 for _, _, etag in acked if where.get(etag) == layout.HISTORY)
    tasks = task_check(results)
    false = sum(1 for r in results for img in r["conflicts"] if r["who"] in labelers[img])
    claims = [k[len(CLAIMS):-5] for k in store.list(CLAIMS)]
    held_at_end = {img for r in results for img, _, _, status, _ in r["handouts"]
                   if status not in (200, 201)}
    littered = [name for name in claims if "cone_img/" + name in annotated
                and "cone_img/" + name not in held_at_end]
    litter = len(littered)
    ok = not (lost or changed or tasks.held_by_two or tasks.surplus or false or litter)
    print(f"  store: {len(annotated)} annotations, {len(acked)} acknowledged saves; lost {lost}, "
          f"changed {changed}, false conflicts {false}; {settle:g} s after the load: "
          f"{len(claims)} claims left, {litter} of them on labelled crops")
    print(f"  tasks: {tasks.line()}: {'OK' if ok else 'FAILED'}")
    if littered:
        print(f"    claims left on labelled crops: {littered[:5]}")
    if tasks.held_by_two or tasks.surplus:
        print(f"    held at once: {tasks.held_by_two[:5]}; beyond need: {tasks.surplus[:5]}")
    return ok


def main() -> int:
    p = arguments(__doc__ or "", labelers=50, seconds=30, crops=5000)
    p.add_argument("--outage", type=float, default=10)
    # A killed worker's claims on saved crops wait for another process's sweep, which leaves a
    # claim ended by a save alone for LEFTOVER_SECONDS (the saving process's cleaner owns it).
    p.add_argument("--settle", type=float, default=LEFTOVER_SECONDS + 10)
    return over_stores(p.parse_args(), run_faults, extra=QUALITY_SERVE, seed=seed_quality)


if __name__ == "__main__":
    sys.exit(main())
