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
import os
import signal
import sys
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

sys.path[:0] = [str(Path(__file__).resolve().parent)]

from appserver import Served, arguments, over_stores, s3_server_pids  # noqa: E402
from loadgen import Labeling, by_route, labelers, print_routes, run  # noqa: E402

from conedata.layout import ANNOTATIONS, CLAIMS  # noqa: E402
from conedata.schema import SchemaError, parse_annotation  # noqa: E402
from conedata.storage import Store  # noqa: E402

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
    acked = {img: (r["who"], etag) for r in results for img, etag in r["saved"]}
    handed: dict[str, set[str]] = defaultdict(set)
    for r in results:
        for img in r["claimed"]:
            handed[img].add(r["who"])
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
    false = sum(1 for r in results for img in r["conflicts"] if stored.get(img) == r["who"])
    claims = [k[len(CLAIMS):-5] for k in store.list(CLAIMS)]
    of_saved = sum(1 for name in claims if "cone_img/" + name in stored)
    ok = not (lost or changed or duplicated or false or of_saved)
    print(f"  store: {len(stored)} annotations, {len(acked)} acknowledged saves; lost {lost}, "
          f"changed {changed}, duplicated claims {duplicated}, false conflicts {false}; "
          f"{settle:g} s after the load: {len(claims)} claims left, {of_saved} of them on saved "
          f"crops: {'OK' if ok else 'FAILED'}")
    return ok


def main() -> int:
    p = arguments(__doc__ or "", labelers=50, seconds=30, crops=5000)
    p.add_argument("--outage", type=float, default=10)
    p.add_argument("--settle", type=float, default=10)
    return over_stores(p.parse_args(), run_faults)


if __name__ == "__main__":
    sys.exit(main())
