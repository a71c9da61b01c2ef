"""The annotation index's shared snapshot: a cold process reads one object, not every annotation."""

from __future__ import annotations

import gzip
import json
import logging
import socket
import threading
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from pipeline_data import annotation, good_store

from app import create_app
from app.index import (
    SNAPSHOT_KEY,
    SNAPSHOT_VERSION,
    AnnotationIndex,
    parse_snapshot,
)
from cli import main
from conedata import synth
from conedata.copy import copy
from conedata.layout import annotation_key
from conedata.schema import Annotation
from conedata.storage import LocalStore, NotFound, S3Store, Store, s3_client

SECRET = "test-secret-key-0123456789abcdef"
COUNT = 30


class Counting:
    """A store that counts the annotation GETs and snapshot GETs made through it."""

    def __init__(self, inner: Store, *, hide_snapshot: bool = False) -> None:
        self.inner = inner
        self.url = inner.url
        self.hide_snapshot = hide_snapshot
        self.gets: list[str] = []
        self._lock = threading.Lock()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def get(self, key: str) -> tuple[bytes, str]:
        with self._lock:
            self.gets.append(key)
        if self.hide_snapshot and key == SNAPSHOT_KEY:
            raise NotFound(key)
        return self.inner.get(key)


@pytest.fixture(params=["moto_store", "seaweed_store"])
def s3store(request: pytest.FixtureRequest) -> S3Store:
    """The stores whose listing reports ETags, where a snapshot is used."""
    return request.getfixturevalue(request.param)


def put_ann(store: Store, crop: synth.SynthCrop, name: str, **changes: Any) -> None:
    body = annotation(crop, image=f"cone_img/{name}", **changes)
    store.put(annotation_key(name), Annotation.model_validate(body).to_json())


def seed(store: Store, count: int = COUNT) -> list[str]:
    """Labelled, rejected, left-right swapped and invalid annotations, and one stats batch."""
    crops = list(synth.generate(6, seed=3))
    names = []
    for i in range(count):
        c = crops[i % len(crops)]
        name = f"c{i:04d}.{c.name.rsplit('.', 1)[1]}"
        names.append(name)
        if i % 7 == 3:
            store.put(annotation_key(name), json.dumps(
                {"schema_version": 1, "status": "rejected", "reject_reason": "blurry",
                 "labeler": "bo"}).encode())
        elif i % 7 == 5:
            swapped = [list(p) for p in reversed(c.keypoints)]
            put_ann(store, c, name, keypoints=swapped, visibility=list(reversed(c.visibility)),
                    labeler="al")
        elif i % 11 == 6:
            store.put(annotation_key(name), b'{"keypoints": [[1, 2], oops')
        else:
            put_ann(store, c, name, labeler="al" if i % 2 else "bo")
    rows = [{"image": f"cone_img/{n}", "labeler": "al", "seconds": 2.0 + i, "status": "labeled",
             "saved_at": 0} for i, n in enumerate(names[:5])]
    store.put("stats/h-1-1-000001.jsonl", "".join(json.dumps(r) + "\n" for r in rows).encode())
    return names


def view(index: AnnotationIndex) -> list[tuple[Any, ...]]:
    """What review shows of each record, JSON-comparable."""
    return [(r.name, r.etag, r.annotation.model_dump(mode="json") if r.annotation else None,
             r.error, r.warnings) for r in index.records()]


def truth(store: Store) -> tuple[list[tuple[Any, ...]], dict[str, Any]]:
    """Records and progress of a cold index that reads every file (no snapshot)."""
    index = AnnotationIndex(Counting(store, hide_snapshot=True), snapshot_after=10**9)
    return view(index), index.progress(100)


def snapshot_now(store: Store) -> AnnotationIndex:
    """An index that read everything and wrote its snapshot (in the background, awaited)."""
    index = AnnotationIndex(store, snapshot_after=10)
    index.refresh()
    index.wait_snapshot(30)
    assert SNAPSHOT_KEY in list(store.list("index/"))
    return index


# --- a cold index reads the snapshot ----------------------------------------------------------

def test_second_index_answers_the_same_from_one_get(s3store: S3Store) -> None:
    seed(s3store)
    first = snapshot_now(s3store)
    expected = view(first)
    assert any(r[4] for r in expected) and any(r[2] is None for r in expected)  # warned, invalid
    counting = Counting(s3store)
    second = AnnotationIndex(counting, snapshot_after=10)
    assert view(second) == expected == truth(s3store)[0]
    assert second.progress(100) == first.progress(100) == truth(s3store)[1]
    assert second.progress(100)["median_seconds"] == 4.0  # the stats batch, from the snapshot
    assert counting.gets == [SNAPSHOT_KEY]  # no annotation, no stats batch read
    second.wait_snapshot(30)
    assert second._writer is None  # nothing read, nothing to write


def test_stale_snapshot_gives_the_current_answer(s3store: S3Store) -> None:
    names = seed(s3store)
    snapshot_now(s3store)
    c = next(iter(synth.generate(1, seed=5)))
    put_ann(s3store, c, names[0], labeler="changed")  # changed
    put_ann(s3store, c, "new_one.jpg", labeler="added")  # added
    s3store.delete(annotation_key(names[1]))  # deleted
    counting = Counting(s3store)
    index = AnnotationIndex(counting, snapshot_after=10**9)
    got = view(index)
    assert got == truth(s3store)[0]
    by_name = {r[0]: r for r in got}
    assert by_name[names[0]][2]["labeler"] == "changed"
    assert by_name["new_one.jpg"][2]["labeler"] == "added"
    assert names[1] not in by_name
    assert len(counting.gets) <= 2 + 1  # two changed files plus the snapshot
    assert sorted(counting.gets) == sorted([SNAPSHOT_KEY, annotation_key(names[0]),
                                            annotation_key("new_one.jpg")])


def _answers(store: Store, paths: tuple[str, ...]) -> dict[str, Any]:
    """The JSON answers of a freshly created app, for a logged-in reviewer."""
    app = create_app({"TESTING": True, "STORE": store, "NO_AUTH": True, "SECRET_KEY": SECRET})
    client = app.test_client()
    token = client.get("/api/session").json["csrf_token"]
    r = client.post("/api/session", json={"labeler": "rev"}, headers={"X-CSRF-Token": token})
    assert r.status_code == 200, r.json
    out = {}
    for p in paths:
        r = client.get(p)
        assert r.status_code == 200, r.json
        out[p] = r.json
    return out


def test_review_and_progress_responses_are_identical_with_a_snapshot(moto_store: S3Store) -> None:
    seed(moto_store)
    paths = ("/api/annotations?limit=500", "/api/annotations?warnings=1",
             "/api/annotations?status=invalid", "/api/progress")
    before = _answers(moto_store, paths)
    snapshot_now(moto_store)
    after = _answers(moto_store, paths)
    assert after == before
    assert before["/api/annotations?limit=500"]["matched"] > 0


# --- broken snapshots are ignored -------------------------------------------------------------

def _lines(store: Store) -> list[dict[str, Any]]:
    return [json.loads(x) for x in gzip.decompress(store.get(SNAPSHOT_KEY)[0]).splitlines()]


def _pack(lines: list[Any]) -> bytes:
    return gzip.compress("".join(json.dumps(x) + "\n" for x in lines).encode())


def _poisoned(lines: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Lines whose records lie (same ETags, another labeler): used only if the check fails."""
    out = [dict(x) for x in lines]
    for x in out[1:-1]:
        if x["ann"] is not None:
            x["ann"] = {**x["ann"], "labeler": "mallory"}
    return out


def _bad(kind: str, good: bytes, lines: list[dict[str, Any]]) -> bytes:
    lying = _poisoned(lines)
    head, body, tail = lying[0], lying[1:-1], lying[-1]
    if kind == "junk":
        return b"\x00\x01 not a snapshot at all"
    if kind == "truncated":
        return good[: len(good) // 2]
    if kind == "not_json":
        return gzip.compress(b"{this is: not json}\n")
    if kind == "json_not_objects":
        return _pack([[1, 2, 3], "x", None])
    if kind == "version":
        return _pack([{**head, "version": SNAPSHOT_VERSION + 1}, *body, tail])
    if kind == "dotdot":
        evil = {**body[0], "name": "../../etc/passwd"}
        return _pack([{**head, "annotations": len(body) + 1}, *body, evil, tail])
    if kind == "count":
        return _pack([head, *body[:-1], tail])  # a line lost: the header's count disagrees
    if kind == "no_tail":
        return _pack([{**head, "annotations": len(body) - 1}, *body])
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["junk", "truncated", "not_json", "json_not_objects", "version",
                                  "dotdot", "count", "no_tail"])
def test_broken_snapshot_is_ignored(s3store: S3Store, kind: str,
                                    caplog: pytest.LogCaptureFixture) -> None:
    seed(s3store)
    snapshot_now(s3store)
    good = s3store.get(SNAPSHOT_KEY)[0]
    expected = truth(s3store)
    s3store.put(SNAPSHOT_KEY, _bad(kind, good, _lines(s3store)))
    with caplog.at_level(logging.WARNING, logger="conedata.app"):
        index = AnnotationIndex(s3store, snapshot_after=10**9)
        assert view(index) == expected[0]
        assert index.progress(100) == expected[1]
    assert any("ignoring the index snapshot" in r.getMessage() for r in caplog.records)


def test_poisoned_snapshot_with_right_etags_would_be_believed(s3store: S3Store) -> None:
    """The control for the test above: the same lying lines, well-formed, are used."""
    seed(s3store)
    snapshot_now(s3store)
    s3store.put(SNAPSHOT_KEY, _pack(_poisoned(_lines(s3store))))
    labelers = {r[2]["labeler"] for r in view(AnnotationIndex(s3store)) if r[2]}
    assert labelers == {"mallory"}


def test_record_the_schema_rejects_is_read_again(s3store: S3Store) -> None:
    names = seed(s3store)
    snapshot_now(s3store)
    lines = _lines(s3store)
    for x in lines[1:-1]:
        if x["name"] == names[0]:
            x["ann"] = {**x["ann"], "visibility": [7] * 6}
    s3store.put(SNAPSHOT_KEY, _pack(lines))
    counting = Counting(s3store)
    assert view(AnnotationIndex(counting)) == truth(s3store)[0]
    assert counting.gets == [SNAPSHOT_KEY, annotation_key(names[0])]


# --- stores without ETags in the listing ------------------------------------------------------

def test_a_file_in_a_folder_under_annotations_is_no_annotation(local_store: LocalStore) -> None:
    """The index names annotations as conedata.layout does: annotations/<name>.json only (a
    nested copy, like validate's stray file, is not a crop of its own in review)."""
    names = seed(local_store, 4)
    local_store.put(f"{annotation_key(names[0])[:-5]}/old.json",
                    local_store.get(annotation_key(names[0]))[0])
    assert sorted(r.name for r in AnnotationIndex(local_store).records()) == sorted(names)


def test_local_store_never_trusts_or_writes_a_snapshot(local_store: LocalStore) -> None:
    names = seed(local_store)
    index = AnnotationIndex(local_store, snapshot_after=1)
    expected = view(index)
    index.wait_snapshot(30)
    assert list(local_store.list("index/")) == []  # a folder's listing has no ETags to check by
    # A snapshot with the files' true ETags but lying records is not believed either.
    planted = AnnotationIndex(local_store, snapshot_after=10**9)
    planted.refresh()
    planted.write_snapshot()
    local_store.put(SNAPSHOT_KEY, _pack(_poisoned(_lines(local_store))))
    counting = Counting(local_store)
    assert view(AnnotationIndex(counting)) == expected
    assert SNAPSHOT_KEY not in counting.gets
    assert len(counting.gets) == len(names) + 1  # every file, and the stats batch


# --- writing ----------------------------------------------------------------------------------

def test_snapshot_is_written_only_after_many_changes(s3store: S3Store) -> None:
    seed(s3store, 8)
    index = AnnotationIndex(s3store, snapshot_after=10, snapshot_interval=0)
    index.refresh()
    index.wait_snapshot(30)
    assert list(s3store.list("index/")) == []  # 8 files + 1 batch read: below 10
    rec = index.records()[0]
    assert rec.annotation is not None
    index.update(rec.name, rec.annotation, rec.etag or "", None, rec.warnings)  # a save: 10
    index.refresh(force=True)
    index.wait_snapshot(30)
    snap = parse_snapshot(s3store.get(SNAPSHOT_KEY)[0])
    assert set(snap.lines) == {r.name for r in index.records()}


@pytest.mark.parametrize("kind", ["local_store", "seaweed_store"])
def test_concurrent_writers_leave_one_whole_snapshot(kind: str,
                                                     request: pytest.FixtureRequest) -> None:
    # Not moto: its in-memory backend itself fails two PUTs of one key at once ("I/O operation
    # on closed file" inside moto), which says nothing about a real store.
    store: Store = request.getfixturevalue(kind)
    names = seed(store)
    a = AnnotationIndex(store, snapshot_after=10**9)
    a.refresh()
    store.delete(annotation_key(names[2]))
    b = AnnotationIndex(store, snapshot_after=10**9)
    b.refresh()
    sizes = {len(a.records()), len(b.records())}
    assert len(sizes) == 2
    for _ in range(5):
        barrier = threading.Barrier(4)
        results: list[bool | BaseException] = []

        def write(index: AnnotationIndex, barrier: threading.Barrier = barrier,
                  results: list[bool | BaseException] = results) -> None:
            barrier.wait()
            try:
                results.append(index.write_snapshot())
            except BaseException as e:  # a thread's exception would be lost otherwise
                results.append(e)

        threads = [threading.Thread(target=write, args=(x,)) for x in (a, b, a, b)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert results == [True] * 4
        snap = parse_snapshot(store.get(SNAPSHOT_KEY)[0])  # raises if torn
        assert len(snap.lines) in sizes


def _dead_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"http://127.0.0.1:{s.getsockname()[1]}"


class DeadWrites(Counting):
    """The live store for reads; PUTs go to an endpoint nobody listens on."""

    def __init__(self, inner: S3Store) -> None:
        super().__init__(inner)
        self.dead = S3Store(s3_client(_dead_endpoint()), inner.bucket, "ds")
        self.puts = 0

    def put(self, key: str, data: bytes, **kwargs: Any) -> str:
        self.puts += 1
        return self.dead.put(key, data, **kwargs)


def test_dead_endpoint_while_writing_only_logs(seaweed_store: S3Store,
                                               caplog: pytest.LogCaptureFixture) -> None:
    seed(seaweed_store)
    expected = truth(seaweed_store)
    dead = DeadWrites(seaweed_store)
    index = AnnotationIndex(dead, snapshot_after=10, snapshot_interval=0)
    with caplog.at_level(logging.WARNING, logger="conedata.app"):
        assert view(index) == expected[0]
        index.wait_snapshot(60)
        assert dead.puts == 1
        assert any("could not write the index snapshot" in r.getMessage()
                   and "cannot reach S3" in r.getMessage() for r in caplog.records)
        index.refresh(force=True)  # still due, tried again and failed again: still answers
        index.wait_snapshot(60)
        assert dead.puts == 2
        assert view(index) == expected[0]
        assert index.progress(100) == expected[1]
    assert list(seaweed_store.list("index/")) == []


# --- the snapshot is not data -----------------------------------------------------------------

def test_validate_build_and_copy_ignore_the_snapshot(tmp_path: Path) -> None:
    store = LocalStore(tmp_path / "s")
    good_store(store, 6)
    runner = CliRunner()
    reports = []
    for planted in (False, True):
        if planted:
            index = AnnotationIndex(store)
            index.refresh()
            assert index.write_snapshot()
        out = tmp_path / f"report{planted}.json"
        res = runner.invoke(main, ["validate", "--store", str(store.root), "--json", str(out)])
        assert res.exit_code == 0, res.output
        reports.append(json.loads(out.read_text()))
        res = runner.invoke(main, ["build", "--store", str(store.root), "--out",
                                   str(tmp_path / f"r{planted}"), "--workers", "1",
                                   "--size", "32", "--formats", "native"])
        assert res.exit_code == 0, res.output
    assert SNAPSHOT_KEY in list(store.list())
    assert reports[0]["counts"] == reports[1]["counts"] and not reports[1]["problems"]
    assert not any("index" in p["key"] for p in reports[1]["problems"])
    files = [sorted(p.relative_to(tmp_path / f"r{x}").as_posix()
                    for p in (tmp_path / f"r{x}").rglob("*")) for x in (False, True)]
    assert files[0] == files[1] and not any("index/" in f for f in files[1])
    dst = LocalStore(tmp_path / "copy")
    copy(store, dst)
    assert list(dst.list("index/")) == [] and list(dst.list("annotations/"))


# --- a refresh and the saves made meanwhile ----------------------------------------------------

class Gated(Counting):
    """A store whose annotation listing waits for `gate` once `listing` is set."""

    def __init__(self, inner: Store) -> None:
        super().__init__(inner)
        self.listing = threading.Event()
        self.gate = threading.Event()
        self.gate.set()

    def entries(self, prefix: str) -> Any:
        self.listing.set()
        assert self.gate.wait(30)
        return self.inner.entries(prefix)


@pytest.mark.parametrize("kind", ["local_store", "seaweed_store"])
def test_a_save_neither_waits_for_a_refresh_nor_is_undone_by_it(
        kind: str, request: pytest.FixtureRequest) -> None:
    store: Store = request.getfixturevalue(kind)
    names = seed(store, 8)
    gated = Gated(store)
    index = AnnotationIndex(gated)
    index.refresh()
    gated.gate.clear()
    gated.listing.clear()
    refreshing = threading.Thread(target=index.refresh, kwargs={"force": True})
    refreshing.start()
    assert gated.listing.wait(10)
    # A save through this process while the store is being listed (the file is not in the
    # listing the refresh gets, as on a store a moment behind).
    crop = next(iter(synth.generate(1, seed=5)))
    ann = Annotation.model_validate(annotation(crop, image="cone_img/new.png", labeler="al"))
    saving = threading.Thread(target=index.update, args=("new.png", ann, "etag-new", 3.0, []))
    saving.start()
    saving.join(5)
    assert not saving.is_alive(), "a save waited for the store's listing"
    gated.gate.set()
    refreshing.join(30)
    recs = {r.name: r for r in index.records()}
    assert recs["new.png"].etag == "etag-new"
    assert set(recs) == {*names, "new.png"}
