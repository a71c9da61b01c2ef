"""The load generator the app benchmarks share: a lean HTTP client, simulated labelers (log in,
next, image, save or reject) and the run that drives them from two client processes, with
p50/p95/p99 per route. The stores and the server they run against are in bench/appserver.py.

Every person logs in before the clock starts: spawning the client processes and importing the
app's modules in them take seconds on a loaded machine, and counting them left a short run with
almost no requests. The window is `seconds` from the moment the last person is logged in.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import random
import socket
import statistics
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, NamedTuple

RETRY_PAUSE = 0.5
RETRYABLE = {0, 502, 503, 504}  # 0: no answer (connection refused or cut)


# --- the client ---------------------------------------------------------------------------------


class Client:
    """A lean keep-alive HTTP/1.1 client on a bare socket. The labelers run on the server's two
    cores, so what they spend is taken from the server: http.client parses every response's
    headers through the email package, at several times the CPU of this."""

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


# --- people -------------------------------------------------------------------------------------


@dataclass
class Person:
    """One simulated user of the app: their client, every answer's latency and status, and what
    they were handed and what was acknowledged (for the benchmark's check of the store)."""

    url: str
    name: str
    client: Client = field(init=False)
    times: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    # when each of `times` was sent, on the machine's monotonic clock
    sent: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    statuses: Counter[str] = field(default_factory=Counter)
    claimed: list[str] = field(default_factory=list)  # crops handed out for a first labeling
    returned: list[tuple[str, str]] = field(default_factory=list)  # (crop, its labeler)
    saved: list[tuple[str, str]] = field(default_factory=list)  # (crop, ETag) acknowledged
    conflicts: list[str] = field(default_factory=list)  # crops whose save was answered 412
    # Every crop handed out: (crop, answered at, its save sent at, the save's last status,
    # handed as returned), times on the machine's monotonic clock (shared by the processes).
    handouts: list[tuple[str, float, float, int, bool]] = field(default_factory=list)
    reviews: list[tuple[str, str, str]] = field(default_factory=list)  # (crop, state, ETag)

    def __post_init__(self) -> None:
        self.client = Client(self.url)

    def call(self, route: str, method: str, path: str, body: Any = None,
             headers: dict[str, str] | None = None) -> tuple[int, bytes]:
        """One request, timed under `route`; status 0 when there was no answer."""
        self.sent[route].append(time.monotonic())
        t0 = time.perf_counter()
        try:
            status, data, _ = self.client.request(method, path, body, headers)
        except OSError:  # also ConnectionError: the worker died under us
            self.client.sock = None
            status, data = 0, b""
        self.times[route].append(time.perf_counter() - t0)
        return status, data

    def log_in(self, give_up_at: float) -> None:
        """Take a session as `name` (no-auth server), retrying while the server cannot answer."""
        while time.monotonic() < give_up_at:
            status, data = self.call("POST /api/session", "GET", "/api/session")
            if status == 200:
                self.client.token = json.loads(data)["csrf_token"]
                status, data = self.call("POST /api/session", "POST", "/api/session",
                                         {"labeler": self.name})
                if status == 200:
                    self.client.token = json.loads(data)["csrf_token"]
                    return
            time.sleep(RETRY_PAUSE)
        raise RuntimeError(f"{self.name} could not log in")

    def result(self) -> dict[str, Any]:
        return {"who": self.name, "times": dict(self.times), "sent": dict(self.sent),
                "statuses": dict(self.statuses),
                "claimed": self.claimed, "returned": self.returned, "saved": self.saved,
                "conflicts": self.conflicts, "reviews": self.reviews, "handouts": self.handouts}


def points(w: int, h: int, rng: random.Random) -> list[list[float]]:
    j = lambda: rng.uniform(-0.3, 0.3)  # noqa: E731
    return [[0.15 * w + j(), 0.82 * h + j()], [0.3 * w + j(), 0.55 * h + j()],
            [0.38 * w + j(), 0.3 * h + j()], [0.62 * w + j(), 0.3 * h + j()],
            [0.7 * w + j(), 0.55 * h + j()], [0.85 * w + j(), 0.82 * h + j()]]


@dataclass(frozen=True)
class Labeling:
    """How a simulated labeler behaves."""

    think: float = 0.0  # seconds looking at each crop
    reject: float = 0.1  # share of crops rejected instead of labelled
    retry_for: float = 0.0  # a save answered 5xx or cut off is sent again, for this long after
    wait_when_empty: bool = False  # on 204 wait and ask again (returned crops may come) or stop
    # Start after a random part of `think`, so that paced labelers are not all in step (all
    # claiming in the same instant every `think` seconds measures a thundering herd).
    stagger: bool = False


def label(p: Person, stop_at: float, how: Labeling, seed: int) -> None:
    """Claim, fetch, look, save (a returned crop on its ETag) until `stop_at`."""
    rng = random.Random(seed)
    if how.stagger:
        time.sleep(rng.uniform(0, how.think))
    while time.monotonic() < stop_at:
        status, data = p.call("POST /api/next", "POST", "/api/next", {})
        p.statuses[f"next {status}"] += 1
        if status == 204:
            if not how.wait_when_empty:
                return
            time.sleep(0.2)
            continue
        if status != 200:
            if how.retry_for:
                time.sleep(RETRY_PAUSE)
            continue
        handed_at = time.monotonic()
        crop = json.loads(data)
        if "returned" in crop:
            p.returned.append((crop["image"], crop["annotation"]["labeler"]))
        else:
            p.claimed.append(crop["image"])
        status, _ = p.call("GET /api/images", "GET", crop["url"])
        p.statuses[f"image {status}"] += 1
        if how.think:
            time.sleep(how.think)
        if rng.random() < how.reject:
            body: dict[str, Any] = {"status": "rejected", "reject_reason": "blurry"}
        else:
            body = {"status": "labeled", "keypoints": points(crop["width"], crop["height"], rng),
                    "visibility": [2] * 6, "color": crop.get("color") or "unknown_cone"}
        cond = {"If-Match": f'"{crop["etag"]}"'} if crop.get("etag") else {"If-None-Match": "*"}
        sent_at = time.monotonic()
        while True:  # like the page's outbox: the same body and precondition until answered
            status, data = p.call("PUT /api/annotations", "PUT", f"/api/annotations/{crop['image']}",
                                  body, {**cond, "X-Labeling-Seconds": "3"})
            p.statuses[f"save {status}"] += 1
            if status not in RETRYABLE or not how.retry_for \
                    or time.monotonic() > stop_at + how.retry_for:
                break
            time.sleep(RETRY_PAUSE)
        p.handouts.append((crop["image"], handed_at, sent_at, status, "returned" in crop))
        if status in (200, 201):
            p.saved.append((crop["image"], json.loads(data)["etag"]))
        elif status == 412:
            p.conflicts.append(crop["image"])


def labelers(n: int, how: Labeling, prefix: str = "bench") -> list[Job]:
    return [Job(f"{prefix}{i:02d}", label, (how, i)) for i in range(n)]


# --- the run ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Job:
    """A person to simulate: their name and what they do, `work(person, stop_at, *args)` (a
    module-level function, so the client processes can find it)."""

    name: str
    work: Callable[..., None]
    args: tuple[Any, ...] = ()


class Ran(NamedTuple):
    results: list[dict[str, Any]]  # Person.result() of each person
    wall: float  # seconds from the start to the last answer
    client_cpu: float  # CPU seconds the client processes spent in that window


def run(url: str, jobs: list[Job], seconds: float,
        on_start: Callable[[float], None] | None = None) -> Ran:
    """Run `jobs` for `seconds` from two client processes (two GILs).

    The clock starts once every person is logged in; `on_start(start)` runs in this process then.
    """
    ctx = mp.get_context("spawn")
    groups = [jobs[i::2] for i in range(min(2, len(jobs)))]
    ready = ctx.Barrier(len(groups) + 1)
    out: Any = ctx.Queue()
    procs = [ctx.Process(target=_group, args=(url, g, seconds, ready, out), daemon=True)
             for g in groups]
    t0 = time.monotonic()
    for proc in procs:
        proc.start()
    ready.wait(timeout=300)
    start = time.monotonic()
    print(f"  client processes up and {len(jobs)} people logged in after {start - t0:.1f} s "
          "(not counted)")
    if on_start is not None:
        on_start(start)
    got = [out.get() for _ in procs]
    wall = time.monotonic() - start
    for proc in procs:
        proc.join()
    return Ran([r for people, _ in got for r in people], wall, sum(cpu for _, cpu in got))


def _group(url: str, jobs: list[Job], seconds: float, ready: Any, out: Any) -> None:
    people = [Person(url, job.name) for job in jobs]
    with ThreadPoolExecutor(len(people)) as pool:
        list(pool.map(lambda p: p.log_in(time.monotonic() + 60), people))
    for p in people:  # the login's answers are not part of the window
        p.times.clear()
        p.sent.clear()
    ready.wait(timeout=300)
    cpu = time.process_time()
    stop_at = time.monotonic() + seconds
    threads = [threading.Thread(target=job.work, args=(p, stop_at, *job.args))
               for job, p in zip(jobs, people, strict=True)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    out.put(([p.result() for p in people], time.process_time() - cpu))


# --- figures ------------------------------------------------------------------------------------


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(int(q * len(xs)), len(xs) - 1)] * 1000


def by_route(results: list[dict[str, Any]]) -> dict[str, list[float]]:
    routes: dict[str, list[float]] = defaultdict(list)
    for r in results:
        for route, ts in r["times"].items():
            routes[route] += ts
    return dict(sorted(routes.items()))


def print_routes(routes: dict[str, list[float]], wall: float, columns: str = "n rate p50 p95 p99"
                 ) -> float:
    """A table of latency per route; returns the worst p95 in ms."""
    cols = {"n": ("n", 7, lambda ts: f"{len(ts)}"),
            "rate": ("req/s", 8, lambda ts: f"{len(ts) / wall:.0f}"),
            "p50": ("p50 ms", 9, lambda ts: f"{statistics.median(ts) * 1000:.1f}"),
            "p95": ("p95 ms", 9, lambda ts: f"{pct(ts, 0.95):.1f}"),
            "p99": ("p99 ms", 9, lambda ts: f"{pct(ts, 0.99):.1f}")}
    chosen = [cols[c] for c in columns.split()]
    print(f"  {'route':<24}" + "".join(f"{title:>{w}}" for title, w, _ in chosen))
    for route, ts in routes.items():
        print(f"  {route:<24}" + "".join(f"{fmt(ts):>{w}}" for _, w, fmt in chosen))
    return max((pct(ts, 0.95) for ts in routes.values()), default=0.0)


def refused(results: list[dict[str, Any]], ok: tuple[str, ...] = ("200", "201", "204")
            ) -> dict[str, int]:
    """The answers that were not a success, counted."""
    got: Counter[str] = Counter()
    for r in results:
        got.update({k: v for k, v in r["statuses"].items() if k.rsplit(" ", 1)[1] not in ok})
    return dict(got)


# --- gold and overlap ---------------------------------------------------------------------------

# The options the quality benchmarks serve with, and what they seed: a share of the crops
# labelled already (overlap candidates, and gold's source), gold crops in and out of the overlap
# set (a crop both gold and overlap was once handed out without end).
OVERLAP, GOLD_RATE = 0.2, 0.1
QUALITY_SERVE = ("--overlap", str(OVERLAP), "--gold-rate", str(GOLD_RATE))
SEED_LABELER = "seed"


def seed_quality(store: Any, crops: list[tuple[str, Any]], labelled: float = 0.05,
                 gold_crops: int = 20) -> None:
    """Label `labelled` of `crops` as SEED_LABELER and make `gold_crops` of those gold, half of
    them in the overlap set."""
    from conedata import layout
    from conedata.labels import overlap, write
    from conedata.schema import Annotation, parse_annotation

    done = crops[:max(50, int(len(crops) * labelled))]

    def ann(name: str, crop: Any, labeler: str) -> Annotation:
        return parse_annotation({
            "schema_version": 1, "image": layout.image_key(name), "width": crop.width,
            "height": crop.height, "status": "labeled",
            "keypoints": [list(p) for p in crop.keypoints], "visibility": list(crop.visibility),
            "color": crop.color, "labeler": labeler, "source": name, "revision": 1})

    inside = [nc for nc in done if overlap.in_overlap(nc[0], OVERLAP)][:gold_crops // 2]
    outside = [nc for nc in done if not overlap.in_overlap(nc[0], OVERLAP)]
    gold = inside + outside[:gold_crops - len(inside)]
    with ThreadPoolExecutor(32) as pool:
        # Through the one writer, as the demos write their ground truth.
        list(pool.map(lambda nc: write.create(store, nc[0], ann(*nc, SEED_LABELER)), done))
        list(pool.map(lambda nc: write.labeling(
            store, layout.gold_key(nc[0]), ann(*nc, "gold"), old=None, etag=None,
            conflict=f"{layout.gold_key(nc[0])} exists"), gold))
    print(f"  seeded {len(done)} labels ({SEED_LABELER}), {len(gold)} gold crops "
          f"({len(inside)} of them in the overlap set); served with {' '.join(QUALITY_SERVE)}")


class TaskCheck(NamedTuple):
    held_by_two: list[str]  # crops two labelers held at once
    surplus: list[str]  # crops handed out more than their tasks need
    surplus_handouts: int

    def line(self) -> str:
        return (f"crops held by two labelers at once {len(self.held_by_two)}, crops handed out "
                f"more than their tasks need {len(self.surplus)} ({self.surplus_handouts} "
                "hand-outs too many)")


def task_check(results: list[dict[str, Any]]) -> TaskCheck:
    """What the hand-outs say, from the labelers' side.

    Held at once: two labelers each had the crop from the answer of `next` until they sent its
    save, and those spans overlap (proven: both were handed it before either saved). Beyond
    need: a labeler handed a crop again after their own save of it was acknowledged (unless it
    came back as returned), or a hand-out whose save was refused as done already or not theirs
    (a first save answered 412, any save 403).
    """
    spans: dict[str, list[tuple[float, float, str]]] = defaultdict(list)
    surplus: Counter[str] = Counter()
    for r in results:
        saved_at: dict[str, float] = {}
        for img, handed, sent, status, returned in sorted(r["handouts"], key=lambda h: h[1]):
            spans[img].append((handed, sent, r["who"]))
            if (img in saved_at and not returned) or status == 403 \
                    or (status == 412 and not returned):
                surplus[img] += 1
            if status in (200, 201):
                saved_at[img] = handed
    held = []
    for img, ss in spans.items():
        ss.sort()
        if any(b[0] < a[1] and a[2] != b[2] for i, a in enumerate(ss) for b in ss[i + 1:]):
            held.append(img)
    return TaskCheck(sorted(held), sorted(surplus), sum(surplus.values()))
