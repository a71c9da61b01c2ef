"""A/B two checkouts of conedata on the store's own S3 requests (SeaweedFS on loopback).

    python bench/ab_s3_store.py --rounds 2 new=. old=/tmp/old

For each tree in turn, in its own process: GET, HEAD and conditional PUT of small objects (the
app's requests: a crop image, an annotation, a claim) from 16 threads, as the app's worker does.
Prints requests/s, p50/p95 latency and the client's CPU per request. One SeaweedFS for every run;
rounds interleave the trees, since this machine's speed drifts from minute to minute. Not part
of `make bench` (a tool for a change, not a figure of the release).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT)]

# Runs in the tree's own process: that tree's conedata first on the path.
CHILD = r'''
import json, os, resource, statistics, sys, time, uuid
from concurrent.futures import ThreadPoolExecutor
sys.path.insert(0, sys.argv[1])
from conedata.storage import S3Store, s3_client
endpoint, bucket, n = sys.argv[2], sys.argv[3], int(sys.argv[4])
store = S3Store(s3_client(endpoint), bucket, "ab")
image = os.urandom(6000)
for i in range(64):
    store.put(f"cone_img/{i}.jpg", image)
def timed(fn, items):
    def one(x):
        t = time.perf_counter(); fn(x); return time.perf_counter() - t
    r0 = resource.getrusage(resource.RUSAGE_SELF); t0 = time.perf_counter()
    with ThreadPoolExecutor(16) as pool:
        lat = sorted(pool.map(one, items))
    wall = time.perf_counter() - t0; r1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return {"req_s": len(lat) / wall, "p50_ms": lat[len(lat) // 2] * 1e3,
            "p95_ms": lat[int(len(lat) * 0.95)] * 1e3, "cpu_us": cpu / len(lat) * 1e6}
run = uuid.uuid4().hex[:6]
out = {
    "GET": timed(lambda i: store.read(f"cone_img/{i % 64}.jpg"), range(n)),
    "HEAD": timed(lambda i: store.etag(f"cone_img/{i % 64}.jpg"), range(n)),
    "PUT if-none-match": timed(lambda i: store.put(f"claims/{run}-{i}.json", b'{"l": 1}',
                                                   if_none_match=True), range(n // 2)),
}
print(json.dumps(out))
'''


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("trees", nargs="+", help="label=path of a checkout")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--requests", type=int, default=3000)
    args = ap.parse_args()
    trees = dict(t.split("=", 1) for t in args.trees)
    from conedata.storage import s3_client
    from conedata.storage.loopback import CREDENTIALS, seaweedfs

    os.environ.update(CREDENTIALS)

    results: dict[str, list[dict[str, dict[str, float]]]] = {label: [] for label in trees}
    with seaweedfs() as endpoint:
        s3_client(endpoint).create_bucket(Bucket="abtest")
        for _ in range(args.rounds):
            for label, tree in trees.items():
                got = subprocess.run([sys.executable, "-c", CHILD, str(Path(tree).resolve()),
                                      endpoint, "abtest", str(args.requests)], check=True,
                                     capture_output=True, text=True, env=os.environ)
                res = json.loads(got.stdout.strip().splitlines()[-1])
                results[label].append(res)
                print(f"  {label}: " + "; ".join(
                    f"{op} {r['req_s']:.0f}/s p50 {r['p50_ms']:.1f} ms p95 {r['p95_ms']:.1f} ms "
                    f"CPU {r['cpu_us']:.0f} us" for op, r in res.items()), flush=True)
    first = next(iter(results))
    for label, runs in results.items():
        for op in runs[0]:
            p95 = sorted(r[op]["p95_ms"] for r in runs)[len(runs) // 2]
            cpu = sorted(r[op]["cpu_us"] for r in runs)[len(runs) // 2]
            base = results[first]
            b95 = sorted(r[op]["p95_ms"] for r in base)[len(base) // 2]
            bcpu = sorted(r[op]["cpu_us"] for r in base)[len(base) // 2]
            print(f"{label} {op}: p95 {p95:.1f} ms ({p95 / b95:.2f}x {first}), "
                  f"CPU {cpu:.0f} us a request ({cpu / bcpu:.2f}x {first})")


if __name__ == "__main__":
    main()
