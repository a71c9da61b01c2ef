"""Benchmark the labeling app: N simulated labelers against gunicorn (2 workers).

Each labeler loops claim (POST /api/next) -> image (GET /api/images/...) -> save (PUT
/api/annotations/...) for a fixed time, on a store of 100,000 crops: a local folder, then the real
SeaweedFS S3 server. Each store gets a stress run (no pause at all: the server's capacity) and a
paced run (each labeler looks at a crop for --think seconds, still far faster than a person).
Prints requests/s and p50/p95/p99 per route, then checks the store: every acknowledged save is
there, no crop was handed to or labelled by two labelers, every JSON is valid.

    python bench/bench_app.py [--labelers 20] [--seconds 20] [--crops 100000] [--stores local,s3]
                              [--think 0.5] [--workers 2] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import random
import resource
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import requests  # noqa: E402

from app.serve import default_threads  # noqa: E402
from conedata import layout, synth  # noqa: E402
from conedata.schema import SchemaError, parse_annotation  # noqa: E402
from conedata.storage import LocalStore, S3Store, Store, s3_client  # noqa: E402
from s3servers import stop  # noqa: E402

CONEDATA = str(Path(sys.executable).parent / "conedata")
SECRET = "bench-secret-0123456789abcdef0123"
TARGET_P95_MS = {"local": 50, "s3": 100}


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def samples() -> list[synth.SynthCrop]:
    return list(synth.generate(8, seed=1))


def crop_names(n: int, kinds: list[synth.SynthCrop]) -> list[tuple[str, synth.SynthCrop]]:
    return [(f"b{i:06d}.{kinds[i % len(kinds)].name.rsplit('.', 1)[1]}", kinds[i % len(kinds)])
            for i in range(n)]


def seed_local(root: Path, n: int) -> LocalStore:
    folder = root / "cone_img"
    folder.mkdir(parents=True)
    for name, crop in crop_names(n, samples()):
        (folder / name).write_bytes(crop.data)  # plain files: the store is a folder
    return LocalStore(root)


def seed_s3(endpoint: str, n: int) -> tuple[S3Store, str]:
    bucket = f"bench-{os.getpid()}"
    client = s3_client(endpoint, pool_size=64)
    client.create_bucket(Bucket=bucket)
    store = S3Store(client, bucket, "ds")
    items = crop_names(n, samples())
    with ThreadPoolExecutor(64) as pool:
        list(pool.map(lambda it: store.put(layout.image_key(it[0]), it[1].data), items))
    return store, f"s3://{bucket}/ds"


@contextmanager
def server(store_url: str, endpoint: str | None, workers: int, threads: int | None) -> Any:
    port = _port()
    cmd = [CONEDATA, "serve", "--store", store_url, "--no-auth", "--port", str(port),
           "--workers", str(workers)]
    threads = threads or default_threads(store_url)
    cmd += ["--threads", str(threads)]
    print(f"  server: conedata serve, gunicorn, {workers} workers x {threads} threads")
    if endpoint:
        cmd += ["--endpoint-url", endpoint]
    log = tempfile.TemporaryFile()  # noqa: SIM115 (closed with the process below)
    proc = subprocess.Popen(cmd, env={**os.environ, "CONEDATA_SECRET_KEY": SECRET}, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                requests.get(url + "/api/session", timeout=5)
                break
            except requests.RequestException:  # not up yet, or busy starting
                if proc.poll() is not None or time.monotonic() > deadline:
                    log.seek(0)
                    raise RuntimeError(log.read().decode()[-3000:]) from None
                time.sleep(0.2)
        yield url, proc.pid
    finally:
        stop(proc)
        log.seek(0)
        tail = log.read().decode()
        if "Traceback" in tail:
            print("server log had a traceback:\n" + tail[-3000:])


def points(w: int, h: int, rng: random.Random) -> list[list[float]]:
    j = lambda: rng.uniform(-0.3, 0.3)  # noqa: E731
    return [[0.15 * w + j(), 0.82 * h + j()], [0.3 * w + j(), 0.55 * h + j()],
            [0.38 * w + j(), 0.3 * h + j()], [0.62 * w + j(), 0.3 * h + j()],
            [0.7 * w + j(), 0.55 * h + j()], [0.85 * w + j(), 0.82 * h + j()]]


class Client:
    """A lean keep-alive HTTP/1.1 client on a bare socket. The labelers run on the server's two
    cores, so what they spend is taken from the server: http.client parses every response's
    headers through the email package, three times the CPU of this [measured]."""

    def __init__(self, url: str) -> None:
        self.host, port = url.removeprefix("http://").split(":")
        self.port = int(port)
        self.sock: socket.socket | None = None
        self.buf = b""
        self.cookie = ""
        self.token = ""

    def _connect(self) -> socket.socket:
        sock = socket.create_connection((self.host, self.port), timeout=60)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock, self.buf = sock, b""
        return sock

    def _read_response(self, sock: socket.socket, method: str) -> tuple[int, bytes, dict[str, str]]:
        while b"\r\n\r\n" not in self.buf:
            more = sock.recv(65536)
            if not more:
                raise ConnectionError("the server closed the connection")
            self.buf += more
        head, _, rest = self.buf.partition(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        status = int(lines[0].split(" ", 2)[1])
        headers = {}
        for line in lines[1:]:
            k, _, v = line.partition(":")
            headers[k.strip().lower()] = v.strip()
        if "chunked" in headers.get("transfer-encoding", ""):
            raise ConnectionError("chunked responses are not expected from this server")
        length = 0 if method == "HEAD" or status in (204, 304) else int(headers.get("content-length", 0))
        while len(rest) < length:
            more = sock.recv(max(65536, length - len(rest)))
            if not more:
                raise ConnectionError("the server closed the connection mid-body")
            rest += more
        body, self.buf = rest[:length], rest[length:]
        if headers.get("connection", "").lower() == "close":
            sock.close()
            self.sock = None
        return status, body, headers

    def request(self, method: str, path: str, body: Any = None,
                headers: dict[str, str] | None = None) -> tuple[int, bytes, dict[str, str]]:
        h = {"Host": f"{self.host}:{self.port}", "X-CSRF-Token": self.token, **(headers or {})}
        if self.cookie:
            h["Cookie"] = self.cookie
        data = b""
        if body is not None:
            data = json.dumps(body).encode()
            h["Content-Type"] = "application/json"
        if data or method in ("POST", "PUT"):
            h["Content-Length"] = str(len(data))
        msg = (f"{method} {path} HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in h.items())
               + "\r\n").encode() + data
        for attempt in range(2):
            sock = self.sock or self._connect()
            try:
                sock.sendall(msg)
                status, payload, got = self._read_response(sock, method)
                break
            except (ConnectionError, OSError):
                sock.close()  # a keep-alive connection the server closed: reconnect once
                self.sock = None
                if attempt:
                    raise
        cookie = got.get("set-cookie")
        if cookie:
            self.cookie = cookie.split(";", 1)[0]
        return status, payload, got


def labeler(args: tuple[str, int, float, float]) -> dict[str, Any]:
    """One simulated labeler; returns its timings, acknowledged saves and claims."""
    url, idx, stop_at, think = args
    me = f"bench{idx:02d}"
    rng = random.Random(idx)
    c = Client(url)
    c.token = json.loads(c.request("GET", "/api/session")[1])["csrf_token"]
    c.token = json.loads(c.request("POST", "/api/session", {"labeler": me})[1])["csrf_token"]
    times: dict[str, list[float]] = defaultdict(list)
    errors: Counter[str] = Counter()
    claimed: list[str] = []
    saved: list[tuple[str, str]] = []
    while time.monotonic() < stop_at:
        t0 = time.perf_counter()
        status, data, _ = c.request("POST", "/api/next", {})
        times["POST /api/next"].append(time.perf_counter() - t0)
        if status == 204:
            break
        if status != 200:
            errors[f"next {status}"] += 1
            continue
        crop = json.loads(data)
        claimed.append(crop["image"])
        t0 = time.perf_counter()
        status, _, _ = c.request("GET", crop["url"])
        times["GET /api/images"].append(time.perf_counter() - t0)
        if status != 200:
            errors[f"image {status}"] += 1
        if think:
            time.sleep(think)
        if rng.random() < 0.1:
            body: dict[str, Any] = {"status": "rejected", "reject_reason": "blurry"}
        else:
            body = {"status": "labeled", "keypoints": points(crop["width"], crop["height"], rng),
                    "visibility": [2] * 6, "color": crop.get("color") or "unknown_cone"}
        t0 = time.perf_counter()
        status, data, _ = c.request("PUT", f"/api/annotations/{crop['image']}", body,
                                    {"If-None-Match": "*", "X-Labeling-Seconds": "3"})
        times["PUT /api/annotations"].append(time.perf_counter() - t0)
        if status == 201:
            saved.append((crop["image"], json.loads(data)["etag"]))
        else:
            errors[f"save {status}"] += 1
    return {"labeler": me, "times": dict(times), "errors": dict(errors), "claimed": claimed,
            "saved": saved}


def run_labelers(url: str, n: int, seconds: float, think: float) -> tuple[list[dict[str, Any]], float]:
    stop_at = time.monotonic() + seconds
    t0 = time.monotonic()
    # Two processes, so the clients' own Python does not queue behind one GIL.
    with mp.get_context("spawn").Pool(min(n, 2)) as pool:
        results = pool.map(_labeler_group, [(url, list(range(i, n, 2)), stop_at, think)
                                            for i in range(min(n, 2))])
    return [r for group in results for r in group], time.monotonic() - t0


def _labeler_group(args: tuple[str, list[int], float, float]) -> list[dict[str, Any]]:
    url, idxs, stop_at, think = args
    out: list[dict[str, Any]] = []
    lock = threading.Lock()

    def one(i: int) -> None:
        r = labeler((url, i, stop_at, think))
        with lock:
            out.append(r)

    threads = [threading.Thread(target=one, args=(i,)) for i in idxs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(int(q * len(xs)), len(xs) - 1)] * 1000


def report(kind: str, results: list[dict[str, Any]], wall: float, label: str) -> float:
    by_route: dict[str, list[float]] = defaultdict(list)
    for r in results:
        for route, ts in r["times"].items():
            by_route[route] += ts
    total = sum(len(v) for v in by_route.values())
    print(f"\n[{kind}] {label}: {len(results)} labelers, {wall:.1f} s, {total} requests, "
          f"{total / wall:.0f} req/s")
    print(f"  {'route':<24}{'n':>7}{'req/s':>8}{'p50 ms':>9}{'p95 ms':>9}{'p99 ms':>9}")
    worst = 0.0
    for route, ts in sorted(by_route.items()):
        p95 = pct(ts, 0.95)
        worst = max(worst, p95)
        print(f"  {route:<24}{len(ts):>7}{len(ts) / wall:>8.0f}{statistics.median(ts) * 1000:>9.1f}"
              f"{p95:>9.1f}{pct(ts, 0.99):>9.1f}")
    errors: Counter[str] = Counter()
    for r in results:
        errors.update(r["errors"])
    if errors:
        print(f"  errors: {dict(errors)}")
    target = TARGET_P95_MS[kind]
    print(f"  worst p95 {worst:.1f} ms (target < {target} ms): {'OK' if worst < target else 'MISSED'}")
    return worst


def verify(store: Store, results: list[dict[str, Any]]) -> bool:
    acked = {img: (r["labeler"], etag) for r in results for img, etag in r["saved"]}
    acks = Counter(img for r in results for img, _ in r["saved"])
    handed: dict[str, set[str]] = defaultdict(set)
    for r in results:
        for img in r["claimed"]:
            handed[img].add(r["labeler"])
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
    redone = sum(r["errors"].get("save 412", 0) for r in results)
    ok = not (invalid or wrong or missing or shared or twice or redone)
    print(f"  store: {len(keys)} annotations, {len(acked)} acknowledged saves; missing {missing}, "
          f"changed {wrong}, invalid JSON {invalid}, crops handed to two labelers {shared}, "
          f"labelled twice {twice}, handed again after saving {redone}: "
          f"{'OK' if ok else 'FAILED'}")
    return ok


def tree_cpu(pids: list[int]) -> float:
    """CPU seconds (user + system) of these processes and all their descendants."""
    total, todo, tick = 0.0, list(pids), os.sysconf("SC_CLK_TCK")
    while todo:
        pid = todo.pop()
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick
            for task in os.listdir(f"/proc/{pid}/task"):
                todo += [int(c) for c in Path(f"/proc/{pid}/task/{task}/children").read_text().split()]
        except (FileNotFoundError, ProcessLookupError, ValueError):
            continue
    return total


def s3_server_pids(endpoint: str | None) -> list[int]:
    """The `weed` process serving `endpoint` (found by its S3 port), if any."""
    if not endpoint:
        return []
    flag = f"-s3.port={endpoint.rsplit(':', 1)[1]}".encode()
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                if flag in Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0"):
                    pids.append(int(entry))
            except OSError:
                continue
    return pids


def phases(kind: str, url: str, server_pid: int, endpoint: str | None,
           args: argparse.Namespace) -> list[dict[str, Any]]:
    """A stress run (no pause between requests), then a paced one (labelers look at a crop).
    Each prints where the machine's CPU went, per crop saved."""
    out = []
    s3 = s3_server_pids(endpoint)
    for think in dict.fromkeys([0.0, args.think]):
        label = "stress, no think time" if not think else f"paced, {think:g} s per crop"
        before = tree_cpu([server_pid]), tree_cpu(s3), child_cpu()
        results, wall = run_labelers(url, args.labelers, args.seconds, think)
        used = tree_cpu([server_pid]) - before[0], tree_cpu(s3) - before[1], child_cpu() - before[2]
        report(kind, results, wall, label)
        crops = max(sum(len(r["saved"]) for r in results), 1)
        print(f"  CPU per crop saved: server {used[0] / crops * 1e3:.2f} ms, S3 server "
              f"{used[1] / crops * 1e3:.2f} ms, load generator {used[2] / crops * 1e3:.2f} ms; "
              f"{sum(used) / wall:.2f} of {os.cpu_count()} cores busy")
        out += results
    return out


def child_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)  # the labeler processes, once joined
    return r.ru_utime + r.ru_stime


def bench(kind: str, args: argparse.Namespace) -> bool:
    tmp = Path(tempfile.mkdtemp(prefix="bench-app-"))
    try:
        t0 = time.monotonic()
        if kind == "local":
            store: Store = seed_local(tmp / "store", args.crops)
            with server(str(tmp / "store"), None, args.workers, args.threads) as (url, pid):
                print(f"\n[{kind}] seeded {args.crops} crops in {time.monotonic() - t0:.1f} s")
                results = phases(kind, url, pid, None, args)
            return verify(store, results)
        from s3servers import seaweedfs

        with seaweedfs() as endpoint:
            store, url_s3 = seed_s3(endpoint, args.crops)
            print(f"\n[{kind}] seeded {args.crops} crops on SeaweedFS in "
                  f"{time.monotonic() - t0:.1f} s")
            with server(url_s3, endpoint, args.workers, args.threads) as (url, pid):
                results = phases(kind, url, pid, endpoint, args)
            return verify(store, results)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--labelers", type=int, default=20)
    p.add_argument("--seconds", type=float, default=20)
    p.add_argument("--crops", type=int, default=100_000)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=None,
                   help="threads per gunicorn worker (default: what `conedata serve` picks)")
    p.add_argument("--think", type=float, default=0.5,
                   help="seconds a labeler looks at a crop in the paced run (0: stress only)")
    p.add_argument("--stores", default="local,s3")
    args = p.parse_args()
    from s3servers import CREDENTIALS

    os.environ.update(CREDENTIALS)
    ok = all([bench(kind, args) for kind in args.stores.split(",")])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
