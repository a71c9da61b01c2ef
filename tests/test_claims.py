"""The claim queue: no crop is ever handed to two labelers, across threads and processes."""

from __future__ import annotations

import json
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

from app.claims import Claim, ClaimQueue, TooManyClaims, claim_key
from conedata.layout import annotation_key
from conedata.schema import iso
from conedata.storage import LocalStore, S3Store, Store, s3_client
from conedata.storage.loopback import stop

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
    """Every thread claims until nothing is left; return (name, labeler) for each claim.

    A labeler at the cap of live claims saves the oldest one it holds, as a labeler would.
    """
    got: list[tuple[str, str]] = []
    lock = threading.Lock()
    start = threading.Barrier(threads)

    def work(t: int) -> None:
        q = queues[t % len(queues)]
        me = f"labeler{t}"
        held: set[str] = set()
        order: list[Claim] = []
        start.wait()
        while True:
            try:
                c = q.next(me, exclude=held)
            except TooManyClaims:
                oldest = order.pop(0)
                q.store.put(annotation_key(oldest.name), b'{"status": "rejected"}')
                q.saved(oldest.name, oldest)
                continue
            if c is None:
                return
            held.add(c.image)
            order.append(c)
            with lock:
                got.append((c.name, me))

    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(work, range(threads)))
    return got


def test_threads_and_two_queues_never_share_a_crop(race_store: Store) -> None:
    # 80 crops for 12 labelers: one of them claims 7 at least, over the cap, so saves happen
    # however evenly the threads share the work.
    names = fill(race_store, 80)
    # Two queues on one store behave like two server processes: they share nothing but it.
    got = drain([ClaimQueue(race_store), ClaimQueue(race_store)], threads=12)
    counts = Counter(n for n, _ in got)
    assert counts.most_common(1)[0][1] == 1, counts.most_common(3)
    assert set(counts) == set(names)
    # What the store holds agrees: one claim file per unsaved crop, naming its labeler.
    owner = dict(got)
    unsaved = [n for n in names if race_store.etag(annotation_key(n)) is None]
    assert 0 < len(unsaved) < len(names)
    for n in unsaved:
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
def serve(store_url: str, endpoint: str | None = None, workers: int = 2,
          extra: tuple[str, ...] = (), auth: tuple[str, ...] = ("--no-auth",)) -> Iterator[str]:
    """`conedata serve` (gunicorn) on a free port, with `extra` options; yield its URL."""
    port = _port()
    cmd = [CONEDATA, "serve", "--store", store_url, *auth, "--port", str(port),
           "--workers", str(workers), "--threads", "8", *extra]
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
            if r.status_code == 429:  # at the cap: save the oldest crop held, then go on
                image = held.pop(0)
                r = s.put(url + f"/api/annotations/{image}",
                          json={"status": "rejected", "reject_reason": "blurry"},
                          headers={"X-CSRF-Token": token, "If-None-Match": "*"}, timeout=30)
                assert r.status_code == 201, r.text
                continue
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


# --- skip, release, the cap and the sweep ------------------------------------------------------


def test_a_labeler_holds_at_most_max_live_claims(race_store: Store) -> None:
    from app.claims.protocol import MAX_LIVE

    fill(race_store, MAX_LIVE + 4)
    q = ClaimQueue(race_store)
    held = [q.next("ann", exclude={c.image for c in []})]
    while len(held) < MAX_LIVE:
        held.append(q.next("ann", exclude={c.image for c in held}))
    with pytest.raises(TooManyClaims, match=f"holds {MAX_LIVE} crops already"):
        q.next("ann", exclude={c.image for c in held})
    # Saved through another process: that claim no longer counts, so one more is allowed.
    other = ClaimQueue(race_store)
    race_store.put(annotation_key(held[0].name), b"{}")
    other.saved(held[0].name, other.current(held[0].name))
    new = q.next("ann", exclude={c.image for c in held})
    assert new is not None and new.name not in {c.name for c in held}
    # Others are not capped by ann's claims.
    assert q.next("bob") is not None


def test_a_release_frees_the_crop_for_everyone_at_once(race_store: Store) -> None:
    fill(race_store, 6)
    q = ClaimQueue(race_store)
    first = q.next("ann")
    q.next("bob")  # the cursor is past ann's crop now
    q.release(first.name, first, skipped=True)
    assert q.current(first.name) is None
    assert q.next("cid").name == first.name  # offered before the cursor's next name
    # ...but not handed straight back to the labeler who skipped it.
    q.release(first.name, q.current(first.name))
    assert q.next("ann", exclude={first.image.replace(first.name, "x")}).name != first.name


def test_the_sweep_deletes_claims_of_saved_crops_and_offers_expired_ones(race_store: Store) -> None:
    from app.claims.housekeeping import ClaimSweeper

    names = fill(race_store, 8)
    now = time.time()
    # Left behind by a process killed before its cleaner ran: crops saved by the claims' holder,
    # live claims (issue 24 item 8: a claim is ended by its holder's save, not by any annotation).
    for n in names[:3]:
        race_store.put(claim_key(n), Claim(n, "gone", now, now + 600).to_json())
        race_store.put(annotation_key(n), json.dumps({
            "status": "rejected", "reject_reason": "blurry", "labeler": "gone",
            "updated_at": iso(now + 5)}).encode())
    # A claim about to expire (its process died holding a spare), and one that stays live.
    race_store.put(claim_key(names[5]), Claim(names[5], "gone", now, now + 100).to_json())
    race_store.put(claim_key(names[6]), Claim(names[6], "dan", now, now + 600).to_json())
    q = ClaimQueue(race_store)
    assert [q.next(f"l{i}").name for i in range(3)] == [names[3], names[4], names[7]]
    got = ClaimSweeper(race_store, q).sweep(now=now + 200)  # names[5] has expired by then
    assert sorted(got.saved) == names[:3] and got.expired == [names[5]]
    left = {k for k in race_store.list("claims/")}
    assert claim_key(names[5]) not in left and claim_key(names[6]) in left
    assert not any(claim_key(n) in left for n in names[:3])
    # The expired crop is handed out at once, though the cursor went past it long ago.
    assert q.next("eve").name == names[5]
    # A second sweep has nothing left to do (the live claim is known until it expires).
    again = ClaimSweeper(race_store, q).sweep(now=now + 200)
    assert (again.saved, again.expired) == ([], [])


def test_the_sweep_finds_claims_released_through_another_process(local_store: LocalStore) -> None:
    from app.claims.housekeeping import ClaimSweeper

    fill(local_store, 6)
    a, b = ClaimQueue(local_store), ClaimQueue(local_store)
    mine = a.next("ann")
    theirs = b.next("bob")
    assert a.next("cid", exclude=set()).name not in {mine.name, theirs.name}
    # ann skips through b; bob's claim is released through a.
    b.release(mine.name, b.current(mine.name), skipped=True)
    a.release(theirs.name, a.current(theirs.name))
    got_a = ClaimSweeper(local_store, a).sweep()
    assert got_a.lost == [mine.name]
    got_b = ClaimSweeper(local_store, b).sweep()
    assert got_b.lost == [theirs.name]
    # Both are offered at once on a, though its cursor is past them.
    assert {a.next("dan").name, a.next("eve").name} == {mine.name, theirs.name}
    # ...and bob, whose claim was let go elsewhere, is not handed it back by b.
    assert b.next("bob").name not in {mine.name, theirs.name}


def _login(s: requests.Session, base: str, name: str) -> str:
    token = s.get(base + "/api/session", timeout=10).json()["csrf_token"]
    return s.post(base + "/api/session", json={"labeler": name},
                  headers={"X-CSRF-Token": token}, timeout=10).json()["csrf_token"]


@pytest.mark.parametrize("kind", ["local", pytest.param("seaweedfs", marks=pytest.mark.s3real)])
def test_skips_through_either_of_two_servers_stick_and_free_the_crop(
        kind: str, tmp_path: Path, request: pytest.FixtureRequest) -> None:
    store, url, endpoint = shared_store(kind, tmp_path, request)
    fill(store, 12)
    with serve(url, endpoint, workers=1) as a, serve(url, endpoint, workers=1) as b:
        ann, bob = requests.Session(), requests.Session()
        t_ann, t_bob = _login(ann, a, "ann"), _login(bob, a, "bob")
        handed: list[str] = []
        released: list[int] = []
        for i in range(10):
            here, there = (a, b)[i % 2], (b, a)[i % 2]
            r = ann.post(here + "/api/next", json={}, headers={"X-CSRF-Token": t_ann}, timeout=30)
            assert r.status_code == 200, r.text
            image = r.json()["image"]
            # Every crop handed out is claimed in the store, by the labeler it went to.
            claim = ClaimQueue(store).current(image.removeprefix("cone_img/"))
            assert claim is not None and claim.labeler == "ann" and claim.live(), image
            handed.append(image)
            # The skip reaches the other process than the one that claimed.
            released.append(ann.delete(there + f"/api/claims/{image}?skip=1",
                                       headers={"X-CSRF-Token": t_ann}, timeout=30).status_code)
        assert released == [204] * 10
        assert len(set(handed)) == 10, handed  # no skipped crop came back to ann
        # Skipped crops are offered to the next labeler at once, before the two never claimed.
        r = bob.post(a + "/api/next", json={}, headers={"X-CSRF-Token": t_bob}, timeout=30)
        assert r.status_code == 200 and r.json()["image"] in handed, r.text


def test_a_labeler_at_the_cap_is_told_so(tmp_path: Path) -> None:
    from app import create_app
    from app.claims.protocol import MAX_LIVE

    store = LocalStore(tmp_path / "store")
    fill(store, MAX_LIVE + 2)
    app = create_app({"STORE": store, "NO_AUTH": True, "SECRET_KEY": SECRET, "TESTING": True})
    c = app.test_client()
    token = c.get("/api/session").json["csrf_token"]
    token = c.post("/api/session", json={"labeler": "ann"},
                   headers={"X-CSRF-Token": token}).json["csrf_token"]
    held: list[str] = []
    for _ in range(MAX_LIVE):
        r = c.post("/api/next", json={"exclude": held}, headers={"X-CSRF-Token": token})
        assert r.status_code == 200
        held.append(r.json["image"])
    r = c.post("/api/next", json={"exclude": held}, headers={"X-CSRF-Token": token})
    assert r.status_code == 429 and "save or skip one first" in r.json["message"]
    assert c.delete(f"/api/claims/{held[0]}?skip=1",
                    headers={"X-CSRF-Token": token}).status_code == 204
    r = c.post("/api/next", json={"exclude": held[1:]}, headers={"X-CSRF-Token": token})
    assert r.status_code == 200 and r.json["image"] not in held
