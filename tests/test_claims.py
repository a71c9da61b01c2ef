"""The claim queue: no crop is ever handed to two labelers, across threads and processes."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import requests

from app.claims import Claim, ClaimQueue, claim_key
from conedata.layout import annotation_key
from conedata.storage import LocalStore, S3Store, Store, s3_client
from s3servers import stop

CONEDATA = str(Path(sys.executable).parent / "conedata")
SECRET = "claims-test-secret-0123456789abcdef"


def tiny_png() -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (24, 32), (255, 200, 0)).save(buf, "PNG")
    return buf.getvalue()


def fill(store: Store, n: int) -> list[str]:
    data = tiny_png()
    names = [f"c{i:04d}.png" for i in range(n)]
    with ThreadPoolExecutor(16) as pool:
        list(pool.map(lambda nm: store.put(f"cone_img/{nm}", data), names))
    return names


@pytest.fixture(params=["local_store",
                        pytest.param("seaweed_store", marks=pytest.mark.s3real)])
def race_store(request: pytest.FixtureRequest) -> Store:
    return request.getfixturevalue(request.param)


def drain(queues: list[ClaimQueue], threads: int) -> list[tuple[str, str]]:
    """Every thread claims until nothing is left; return (name, labeler) for each claim."""
    got: list[tuple[str, str]] = []
    lock = threading.Lock()
    start = threading.Barrier(threads)

    def work(t: int) -> None:
        q = queues[t % len(queues)]
        me = f"labeler{t}"
        held: set[str] = set()
        start.wait()
        while True:
            c = q.next(me, exclude=held)
            if c is None:
                return
            held.add(c.image)
            with lock:
                got.append((c.name, me))

    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(work, range(threads)))
    return got


def test_threads_and_two_queues_never_share_a_crop(race_store: Store) -> None:
    names = fill(race_store, 40)
    # Two queues on one store behave like two server processes: they share nothing but it.
    got = drain([ClaimQueue(race_store), ClaimQueue(race_store)], threads=12)
    counts = Counter(n for n, _ in got)
    assert counts.most_common(1)[0][1] == 1, counts.most_common(3)
    assert set(counts) == set(names)
    # What the store holds agrees: one claim file per crop, naming the labeler who got it.
    owner = dict(got)
    for n in names[:10]:
        c = ClaimQueue(race_store).current(n)
        assert c is not None and c.labeler == owner[n] and c.live()


def test_expired_claim_is_taken_over_by_exactly_one(race_store: Store) -> None:
    fill(race_store, 1)
    old = Claim("c0000.png", "gone", time.time() - 100, time.time() - 10)
    race_store.put(claim_key("c0000.png"), old.to_json())
    got = drain([ClaimQueue(race_store), ClaimQueue(race_store)], threads=10)
    assert len(got) == 1
    assert ClaimQueue(race_store).current("c0000.png").labeler == got[0][1]


def test_live_claims_of_others_and_annotated_crops_are_skipped(local_store: LocalStore) -> None:
    fill(local_store, 4)
    local_store.put(annotation_key("c0000.png"), b'{"status": "rejected"}')
    other = ClaimQueue(local_store)
    assert other.next("bob").name == "c0001.png"
    q = ClaimQueue(local_store)
    assert q.next("ann").name == "c0002.png"
    assert q.next("ann", exclude={"cone_img/c0002.png"}).name == "c0003.png"
    assert q.next("ann", exclude={"cone_img/c0002.png", "cone_img/c0003.png"}) is None
    # An annotation saved through another process after our listing is still seen.
    local_store.put(annotation_key("c0001.png"), b"{}")
    other.release("c0001.png", other.current("c0001.png"))
    assert q.next("cid", exclude=set()) is None


def test_a_claim_is_rechecked_against_a_save_that_raced_it(local_store: LocalStore) -> None:
    fill(local_store, 1)

    class SavesBetween(LocalStore):
        """Someone saves the crop between our annotation check and our claim."""

        def put(self, key: str, data: bytes, **kw: Any) -> str:
            etag = super().put(key, data, **kw)
            if key.startswith("claims/") and not super().etag(annotation_key("c0000.png")):
                super().put(annotation_key("c0000.png"), b"{}")
            return etag

    store = SavesBetween(local_store.root)
    assert ClaimQueue(store).next("ann") is None
    assert store.etag(claim_key("c0000.png")) is None  # our claim was withdrawn


@pytest.mark.parametrize("ahead", [False, True])
def test_a_crop_saved_through_another_process_is_not_handed_back(local_store: LocalStore,
                                                                 ahead: bool) -> None:
    fill(local_store, 6)
    a = ClaimQueue(local_store, ahead=ahead)
    b = ClaimQueue(local_store)
    first = a.next("ann")
    assert a.next("ann") == first  # a reloaded page resumes its crop
    # The save lands on the other process (a new connection may go to either).
    local_store.put(annotation_key(first.name), b"{}")
    b.saved(first.name, b.current(first.name))
    again = a.next("ann")
    assert again is not None and again.name != first.name
    # A crop claimed for review is resumed only while it is unsaved, too.
    c = ClaimQueue(local_store)
    assert c.renew(first.name, "rev") is not None
    assert c.next("rev").name != first.name


def test_two_processes_never_hand_one_labeler_the_same_crop(local_store: LocalStore,
                                                            monkeypatch) -> None:
    monkeypatch.setattr("app.claims.protocol.AHEAD_MIN_LEFT", 0)  # claim ahead even with 6 crops left
    fill(local_store, 6)
    a, b = ClaimQueue(local_store, ahead=True), ClaimQueue(local_store)
    first = a.next("ann")
    deadline = time.monotonic() + 10  # a claims a spare for ann's next request behind it
    while len(list(local_store.list("claims/"))) < 2:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    # ann's next request lands on b: neither the crop a handed out nor a's spare is hers again.
    from_b = b.next("ann")
    local_store.put(annotation_key(first.name), b"{}")
    a.saved(first.name, first)
    from_a = a.next("ann")
    assert len({first.name, from_b.name, from_a.name}) == 3


def test_claiming_reads_the_listing_page_by_page(local_store: LocalStore) -> None:
    folder = local_store.root / "cone_img"
    folder.mkdir(parents=True)
    data = tiny_png()
    for i in range(2500):
        (folder / f"c{i:05d}.png").write_bytes(data)

    class Counting(LocalStore):
        listed = 0

        def list(self, prefix: str = "", *, start_after: str | None = None) -> Iterator[str]:
            for key in super().list(prefix, start_after=start_after):
                Counting.listed += 1
                yield key

    q = ClaimQueue(Counting(local_store.root))
    for _ in range(20):
        assert q.next("ann", exclude=set()) is not None
    # 20 claims read one page of names, not the whole store (and never once per request).
    assert Counting.listed <= 1025


# --- real server processes ---------------------------------------------------------------------


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def serve(store_url: str, endpoint: str | None = None, workers: int = 2) -> Iterator[str]:
    """`conedata serve` (gunicorn) on a free port; yield its URL."""
    port = _port()
    cmd = [CONEDATA, "serve", "--store", store_url, "--no-auth", "--port", str(port),
           "--workers", str(workers), "--threads", "8"]
    if endpoint:
        cmd += ["--endpoint-url", endpoint]
    env = {**os.environ, "CONEDATA_SECRET_KEY": SECRET}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"serve exited: {proc.stdout.read().decode()[-3000:]}")
            try:
                if requests.get(url + "/api/session", timeout=5).status_code == 200:
                    break
            except requests.RequestException:  # not up yet, or busy starting
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("serve did not start in 30 s")
            time.sleep(0.1)
        yield url
    finally:
        stop(proc)


def http_drain(urls: list[str], threads: int) -> list[tuple[str, str]]:
    got: list[tuple[str, str]] = []
    lock = threading.Lock()
    start = threading.Barrier(threads)

    def work(t: int) -> None:
        s = requests.Session()
        base = urls[0]
        token = s.get(base + "/api/session", timeout=10).json()["csrf_token"]
        r = s.post(base + "/api/session", json={"labeler": f"l{t}"},
                   headers={"X-CSRF-Token": token}, timeout=10)
        token = r.json()["csrf_token"]
        held: list[str] = []
        start.wait()
        i = t
        while True:
            url = urls[i % len(urls)]  # every request may land on another process
            i += 1
            r = s.post(url + "/api/next", json={"exclude": held},
                       headers={"X-CSRF-Token": token}, timeout=30)
            if r.status_code == 204:
                return
            assert r.status_code == 200, r.text
            held.append(r.json()["image"])
            with lock:
                got.append((r.json()["image"], f"l{t}"))

    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(work, range(threads)))
    return got


def shared_store(kind: str, tmp_path: Path,
                 request: pytest.FixtureRequest) -> tuple[Store, str, str | None]:
    """(store, its URL for `conedata serve`, S3 endpoint) of a fresh folder or SeaweedFS bucket."""
    if kind == "local":
        return LocalStore(tmp_path / "store"), str(tmp_path / "store"), None
    endpoint = request.getfixturevalue("seaweed_endpoint")
    bucket = f"srv-{os.getpid()}-{time.time_ns() % 10**12}"
    s3_client(endpoint).create_bucket(Bucket=bucket)
    return S3Store(s3_client(endpoint), bucket, "ds"), f"s3://{bucket}/ds", endpoint


@pytest.mark.parametrize("kind", ["local", pytest.param("seaweedfs", marks=pytest.mark.s3real)])
def test_two_servers_many_threads_never_share_a_crop(kind: str, tmp_path: Path,
                                                     request: pytest.FixtureRequest) -> None:
    store, url, endpoint = shared_store(kind, tmp_path, request)
    names = fill(store, 60)
    with serve(url, endpoint) as a, serve(url, endpoint) as b:
        got = http_drain([a, b], threads=16)
    counts = Counter(img for img, _ in got)
    assert counts.most_common(1)[0][1] == 1, counts.most_common(3)
    assert set(counts) == {f"cone_img/{n}" for n in names}


def test_served_queue_deletes_the_claims_of_saved_crops_in_batches(race_store: Store,
                                                                   monkeypatch) -> None:
    names = fill(race_store, 30)
    q = ClaimQueue(race_store, background_release=True)
    calls: list[int] = []
    real = race_store.delete_many
    monkeypatch.setattr(race_store, "delete_many", lambda keys: (calls.append(len(keys)), real(keys))[1])
    claims = [q.next(f"ann{i}") for i in range(len(names))]
    assert sorted(c.name for c in claims if c) == names
    kept = claims.pop()  # still being labelled: its claim must stay
    for c in claims:
        race_store.put(annotation_key(c.name), b"{}")
        q.saved(c.name, c)
    deadline = time.monotonic() + 10
    while race_store.etag(claim_key(claims[-1].name)) is not None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert [k for k in race_store.list("claims/")] == [claim_key(kept.name)]
    assert sum(calls) == len(claims) and len(calls) < len(claims)  # batched, none twice


def test_claim_cleaner_survives_a_store_that_fails(local_store: LocalStore, monkeypatch,
                                                   caplog) -> None:
    from conedata.storage import StoreUnavailable

    names = fill(local_store, 4)
    q = ClaimQueue(local_store, background_release=True)
    claims = [q.next(f"ann{i}") for i in range(len(names))]
    real = local_store.delete_many
    failing = [True]

    def flaky(keys: list[str]) -> None:
        if failing[0]:
            failing[0] = False
            raise StoreUnavailable("disk gone for a moment")
        real(keys)

    monkeypatch.setattr(local_store, "delete_many", flaky)
    q.saved(claims[0].name, claims[0])
    deadline = time.monotonic() + 10
    while failing[0] and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.1)
    assert any("could not delete the claims" in r.getMessage() for r in caplog.records)
    for c in claims[1:]:
        q.saved(c.name, c)
    while list(local_store.list("claims/")) != [claim_key(claims[0].name)] and time.monotonic() < deadline:
        time.sleep(0.05)
    # The failed batch's claim stays (it expires); the cleaner went on with the next ones.
    assert list(local_store.list("claims/")) == [claim_key(claims[0].name)]


@pytest.mark.parametrize("kind", ["local", pytest.param("seaweedfs", marks=pytest.mark.s3real)])
def test_a_labeler_whose_requests_alternate_between_two_servers_saves_each_crop_once(
        kind: str, tmp_path: Path, request: pytest.FixtureRequest) -> None:
    store, url, endpoint = shared_store(kind, tmp_path, request)
    names = fill(store, 8)
    with serve(url, endpoint) as a, serve(url, endpoint) as b:
        s = requests.Session()
        token = s.get(a + "/api/session", timeout=10).json()["csrf_token"]
        token = s.post(a + "/api/session", json={"labeler": "ann"},
                       headers={"X-CSRF-Token": token}, timeout=10).json()["csrf_token"]
        handed: list[str] = []
        for i in range(len(names) + 1):
            # Claims on one server, saves on the other: what a browser whose keep-alive
            # connection was closed between two requests may do.
            r = s.post((a, b)[i % 2] + "/api/next", json={}, headers={"X-CSRF-Token": token},
                       timeout=30)
            if r.status_code == 204:
                break
            assert r.status_code == 200, r.text
            image = r.json()["image"]
            handed.append(image)
            r = s.put((b, a)[i % 2] + f"/api/annotations/{image}",
                      json={"status": "rejected", "reject_reason": "blurry"},
                      headers={"X-CSRF-Token": token, "If-None-Match": "*"}, timeout=30)
            assert r.status_code == 201, (image, r.status_code, r.text)
    assert sorted(handed) == [f"cone_img/{n}" for n in names]
