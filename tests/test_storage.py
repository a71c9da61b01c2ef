"""The store contract, run on a folder, on moto and on a real SeaweedFS S3 server."""

from __future__ import annotations

import errno
import multiprocessing
import os
import shutil
import socket
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from conedata.storage import (
    Entry,
    InvalidKey,
    LocalStore,
    NotAStore,
    NotFound,
    PreconditionFailed,
    S3Store,
    Store,
    StoreError,
    StoreUnavailable,
    TooLarge,
    md5_etag,
    open_store,
    s3_client,
)
from conedata.storage.s3 import parse_listing

BAD_KEYS = [
    "../escape.json",
    "cone_img/../../etc/passwd",
    "/etc/passwd",
    "cone_img\\x.jpg",
    "cone_img/x\x00.jpg",
    "",
    "a//b",
    "./a",
    ".locks/x",
    "C:/windows",
    "x" * 2000,
]


def test_put_get_roundtrip(store: Store) -> None:
    etag = store.put("cone_img/a.jpg", b"\xff\xd8bytes")
    data, got = store.get("cone_img/a.jpg")
    assert data == b"\xff\xd8bytes"
    assert got == etag == md5_etag(b"\xff\xd8bytes")
    assert store.etag("cone_img/a.jpg") == etag
    assert store.etag("cone_img/missing.jpg") is None


def test_get_missing_is_not_found(store: Store) -> None:
    with pytest.raises(NotFound):
        store.get("annotations/nothing.json")


def test_read_roundtrip(store: Store) -> None:
    for key in ["cone_img/a.jpg", 'cone_img/odd name, "q" \u00fc+1~(x).jpg', "annotations/a.jpg.json"]:
        store.put(key, b"\xff\xd8bytes of " + key.encode())
        assert store.read(key) == store.get(key)[0] == b"\xff\xd8bytes of " + key.encode()
    store.put("cone_img/empty.jpg", b"")
    assert store.read("cone_img/empty.jpg") == b""


def test_read_missing_is_not_found(store: Store) -> None:
    with pytest.raises(NotFound):
        store.read("annotations/nothing.json")
    store.put("cone_img/dir/x.jpg", b"x")
    with pytest.raises(NotFound):
        store.read("cone_img/dir")  # a folder locally, a missing key on S3


def test_read_concurrently(store: Store) -> None:
    keys = [f"cone_img/{i:03d}.jpg" for i in range(100)]
    with ThreadPoolExecutor(16) as pool:
        list(pool.map(lambda k: store.put(k, k.encode() * 50), keys))
        assert list(pool.map(store.read, keys)) == [k.encode() * 50 for k in keys]


def test_if_none_match_creates_once(store: Store) -> None:
    store.put("claims/a.jpg.json", b"first", if_none_match=True)
    with pytest.raises(PreconditionFailed):
        store.put("claims/a.jpg.json", b"second", if_none_match=True)
    assert store.get("claims/a.jpg.json")[0] == b"first"


def test_if_match_updates_only_current(store: Store) -> None:
    e1 = store.put("annotations/a.jpg.json", b"v1", if_none_match=True)
    e2 = store.put("annotations/a.jpg.json", b"v2", if_match=e1)
    with pytest.raises(PreconditionFailed):
        store.put("annotations/a.jpg.json", b"v3", if_match=e1)
    assert store.get("annotations/a.jpg.json") == (b"v2", e2)
    # Quoted HTTP-style ETags are accepted too.
    store.put("annotations/a.jpg.json", b"v4", if_match=f'"{e2}"')
    assert store.get("annotations/a.jpg.json")[0] == b"v4"


def test_if_match_on_missing_key_fails(store: Store) -> None:
    with pytest.raises(PreconditionFailed):
        store.put("annotations/none.json", b"x", if_match=md5_etag(b"x"))
    assert store.etag("annotations/none.json") is None


def test_delete(store: Store) -> None:
    etag = store.put("claims/c.json", b"c")
    with pytest.raises(PreconditionFailed):
        store.delete("claims/c.json", if_match=md5_etag(b"other"))
    store.delete("claims/c.json", if_match=etag)
    assert store.etag("claims/c.json") is None
    with pytest.raises(NotFound):
        store.delete("claims/c.json")


def test_delete_many_removes_what_exists_and_ignores_the_rest(store: Store) -> None:
    keys = [f"claims/c{i:04d}.json" for i in range(1203)]  # two DeleteObjects requests on S3
    for key in keys[::2]:
        store.put(key, b"c", durable=False)
    store.put("claims/kept.json", b"k")
    store.delete_many(keys)
    assert list(store.list("claims/")) == ["claims/kept.json"]
    store.delete_many([])  # nothing to do, no request


def test_list_sorted_with_prefix_and_start_after(store: Store) -> None:
    keys = ["cone_img/b.jpg", "cone_img/a.jpg", "cone_img/a.b.jpg", "cone_img/a-1.jpg",
            "annotations/a.jpg.json", "cone_imgs/z.jpg"]
    for k in keys:
        store.put(k, k.encode())
    assert list(store.list("cone_img/")) == sorted(k for k in keys if k.startswith("cone_img/"))
    assert list(store.list()) == sorted(keys)
    assert list(store.list("cone_img/", start_after="cone_img/a.jpg")) == ["cone_img/b.jpg"]
    assert list(store.list("cone_img/a")) == ["cone_img/a-1.jpg", "cone_img/a.b.jpg",
                                              "cone_img/a.jpg"]
    sizes = {e.key: e.size for e in store.entries("annotations/")}
    assert sizes == {"annotations/a.jpg.json": len(b"annotations/a.jpg.json")}


def test_a_read_with_a_limit_refuses_a_larger_object_unread(store: Store) -> None:
    store.put("cone_img/big.jpg", b"x" * 1000)
    store.put("cone_img/small.jpg", b"y" * 10)
    with pytest.raises(TooLarge) as e:
        store.read("cone_img/big.jpg", limit=999)
    assert (e.value.key, e.value.size) == ("cone_img/big.jpg", 1000)
    assert store.read("cone_img/big.jpg", limit=1000) == b"x" * 1000  # at the limit is fine
    assert store.read("cone_img/small.jpg", limit=999) == b"y" * 10  # the store still answers
    with pytest.raises(NotFound):
        store.read("cone_img/none.jpg", limit=10)


@pytest.mark.parametrize("kind", ["local", "moto"])
def test_nested_keys_in_full_key_order(request: pytest.FixtureRequest, kind: str) -> None:
    """Folders sort by full key as on AWS ("a.b" < "a/x"); SeaweedFS lists folders first."""
    store = request.getfixturevalue(f"{kind}_store")
    keys = ["d/a/x.jpg", "d/a.b.jpg", "d/a", "d/b.jpg"]
    for k in keys[:2] + keys[3:]:
        store.put(k, b"x")
    assert list(store.list("d/")) == ["d/a.b.jpg", "d/a/x.jpg", "d/b.jpg"]
    assert list(store.list("d/", start_after="d/a.b.jpg")) == ["d/a/x.jpg", "d/b.jpg"]


def test_list_streams_past_one_page(store: Store) -> None:
    # S3 pages hold 1000 keys: 1100 forces a second page on both S3 stores.
    keys = [f"cone_img/{i:05d}.jpg" for i in range(1100)]
    with ThreadPoolExecutor(16) as pool:
        list(pool.map(lambda k: store.put(k, b"x"), keys))
    it = store.list("cone_img/")
    assert next(it) == keys[0]  # a generator: the first key comes before the listing ends
    assert [keys[0], *it] == keys


ODD_KEYS = ["cone_img/a b.jpg", "cone_img/a+b.jpg", "cone_img/100%.jpg", "cone_img/ü~(x).jpg",
            'cone_img/"q",&<x>.jpg', "cone_img/a=b?c#d.jpg", "cone_img/日本.jpg"]


@pytest.mark.parametrize("kind", ["moto", pytest.param("seaweed", marks=pytest.mark.s3real)])
def test_listing_lists_what_boto3_lists(request: pytest.FixtureRequest, kind: str) -> None:
    """The store's own ListObjectsV2 and ElementTree parser against boto3's paginator: the same
    keys, sizes and ETags, in the same order, for keys that need encoding too."""
    store: S3Store = request.getfixturevalue(f"{kind}_store")
    for i, key in enumerate(ODD_KEYS):
        store.put(key, b"x" * i)
    store.put("annotations/a.json", b"{}")
    ours = list(store.entries("cone_img/"))
    pages = store.client.get_paginator("list_objects_v2").paginate(
        Bucket=store.bucket, Prefix=store.prefix + "cone_img/")
    boto3s = [Entry(o["Key"][len(store.prefix):], o["Size"], o["ETag"].strip('"'))
              for page in pages for o in page.get("Contents", [])]
    assert ours == boto3s
    assert {e.key: e.size for e in ours} == {k: i for i, k in enumerate(ODD_KEYS)}
    after = sorted(ODD_KEYS)[2]
    assert list(store.list("cone_img/", start_after=after)) == [e.key for e in ours
                                                                if e.key > after]


@pytest.mark.parametrize("encoding, listed", [("<EncodingType>url</EncodingType>", "a b+c%.jpg"),
                                             ("", "a+b%2Bc%25.jpg")])
def test_listing_decodes_keys_only_when_told(encoding: str, listed: str) -> None:
    """A server that ignores encoding-type=url sends keys as they are: nothing to decode."""
    page = (f'<ListBucketResult xmlns="http://s3.amazonaws.com/doc/2006-03-01/">{encoding}'
            f"<IsTruncated>false</IsTruncated><Contents><Key>ds/cone_img/a+b%2Bc%25.jpg</Key>"
            f"<Size>7</Size><ETag>&quot;e&quot;</ETag></Contents></ListBucketResult>").encode()
    assert parse_listing(page, "http://s3", "s3://b/ds") == ([(f"ds/cone_img/{listed}", 7, '"e"')],
                                                             None)


def test_listing_of_garbage_is_a_store_error() -> None:
    with pytest.raises(StoreUnavailable, match="not XML"):
        parse_listing(b"<html>not a listing", "http://s3", "s3://b/ds")


def test_truncated_listing_gives_its_continuation_token() -> None:
    page = (b"<ListBucketResult><IsTruncated>true</IsTruncated><NextContinuationToken>t1"
            b"</NextContinuationToken><Contents><Key>k</Key><Size>1</Size></Contents>"
            b"</ListBucketResult>")
    assert parse_listing(page, "http://s3", "s3://b") == ([("k", 1, None)], "t1")


@pytest.mark.parametrize("key", BAD_KEYS, ids=repr)
def test_bad_keys_refused(store: Store, key: str) -> None:
    with pytest.raises(InvalidKey):
        store.put(key, b"x")
    with pytest.raises(InvalidKey):
        store.get(key)
    with pytest.raises(InvalidKey):
        store.read(key)
    with pytest.raises(InvalidKey):
        store.delete(key)
    with pytest.raises(InvalidKey):
        store.delete_many(["claims/fine.json", key])
    assert list(store.list()) == []


@pytest.mark.parametrize("kind", ["local", pytest.param("seaweed", marks=pytest.mark.s3real)])
def test_threads_racing_on_one_key(request: pytest.FixtureRequest, kind: str) -> None:
    """Of 16 threads creating one claim, exactly one wins; of 16 updating one ETag, one wins.
    Not on moto's server: it checks a condition and writes in two steps (two of 16 won there)."""
    store: Store = request.getfixturevalue(f"{kind}_store")

    def create(i: int) -> bool:
        try:
            store.put("claims/race.json", f"t{i}".encode(), if_none_match=True)
            return True
        except PreconditionFailed:
            return False

    with ThreadPoolExecutor(16) as pool:
        assert sum(pool.map(create, range(16))) == 1
    etag = store.etag("claims/race.json")

    def update(i: int) -> bool:
        try:
            store.put("claims/race.json", f"u{i}".encode(), if_match=etag)
            return True
        except PreconditionFailed:
            return False

    with ThreadPoolExecutor(16) as pool:
        assert sum(pool.map(update, range(16))) == 1


def _race(root: str, who: str, start: float, n: int, queue: multiprocessing.Queue) -> None:
    store = LocalStore(root)
    while time.time() < start:
        pass
    wins = []
    for i in range(n):
        try:
            store.put(f"claims/{i}.json", (who * 4096).encode(), if_none_match=True)
            wins.append(i)
        except PreconditionFailed:
            pass
    queue.put((who, wins))


def test_two_processes_racing_locally(tmp_path: Path) -> None:
    """Two processes create the same 200 keys at once: each key has one winner, never torn."""
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    start = time.time() + 1.5
    procs = [ctx.Process(target=_race, args=(str(tmp_path), w, start, 200, queue)) for w in "ab"]
    for p in procs:
        p.start()
    results = dict(queue.get(timeout=60) for _ in procs)
    for p in procs:
        p.join(10)
    assert sorted(results["a"] + results["b"]) == list(range(200))
    store = LocalStore(tmp_path)
    for i in range(200):
        data, _ = store.get(f"claims/{i}.json")
        winner = "a" if i in results["a"] else "b"
        assert data == (winner * 4096).encode()
    assert not list((tmp_path / ".tmp").iterdir())  # no temp file left behind


def test_local_write_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A write that fails half way leaves the old bytes and no temp file."""
    store = LocalStore(tmp_path)
    store.put("annotations/a.json", b"old")

    def boom(*args: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("conedata.storage.local.os.replace", boom)
    with pytest.raises(StoreUnavailable, match="No space left"):
        store.put("annotations/a.json", b"new" * 1000)
    monkeypatch.undo()
    assert store.get("annotations/a.json")[0] == b"old"
    assert not list((tmp_path / ".tmp").iterdir())


def test_local_symlink_escape_refused(tmp_path: Path) -> None:
    outside = tmp_path / "outside"
    outside.mkdir()
    root = tmp_path / "store"
    root.mkdir()
    (root / "cone_img").symlink_to(outside)
    with pytest.raises(InvalidKey):
        LocalStore(root).put("cone_img/x.jpg", b"x")
    assert not list(outside.iterdir())


def _dead_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_dead_endpoint_is_unavailable_not_a_hang() -> None:
    endpoint = f"http://127.0.0.1:{_dead_port()}"
    store = open_store("s3://cones/x", endpoint_url=endpoint)
    t = time.monotonic()
    for op in (lambda: store.get("a"), lambda: store.read("a"), lambda: store.put("a", b"x"),
               lambda: list(store.list()), lambda: store.delete_many(["a"])):
        with pytest.raises(StoreUnavailable, match=endpoint.replace(".", r"\.")):
            op()
    assert time.monotonic() - t < 60


def test_missing_bucket_is_a_clear_error(moto_endpoint: str) -> None:
    store = open_store("s3://no-such-bucket-here/x", moto_endpoint)
    for op in (lambda: store.get("a"), lambda: store.read("a"), lambda: list(store.list()),
               lambda: store.put("a", b"x"), lambda: store.put("a", b"x", if_match="e"),
               lambda: store.delete_many(["a"])):
        with pytest.raises(NotAStore, match="no-such-bucket-here"):
            op()


def test_read_on_a_missing_bucket_of_a_real_server(seaweed_endpoint: str) -> None:
    store = open_store("s3://no-such-bucket-here/x", seaweed_endpoint)
    with pytest.raises(StoreError, match="no-such-bucket-here"):
        store.read("a")


def test_local_read_refuses_symlink_escape(tmp_path: Path) -> None:
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "x.jpg").write_bytes(b"secret")
    root = tmp_path / "store"
    root.mkdir()
    (root / "cone_img").symlink_to(outside)
    with pytest.raises(InvalidKey):
        LocalStore(root).read("cone_img/x.jpg")


def test_local_read_refuses_a_folder_that_appears_as_an_escape(tmp_path: Path) -> None:
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "x.jpg").write_bytes(b"secret")
    store = LocalStore(tmp_path / "store")
    store.put("annotations/a.json", b"a")
    with pytest.raises(NotFound):
        store.read("cone_img/x.jpg")  # no folder yet
    (tmp_path / "store/cone_img").symlink_to(outside)
    with pytest.raises(InvalidKey):
        store.read("cone_img/x.jpg")


def test_pool_sized_for_concurrency() -> None:
    assert s3_client("http://127.0.0.1:9").meta.config.max_pool_connections >= 32


@pytest.mark.parametrize(
    ("url", "kind", "where"),
    [("s3://cones/data/v1", S3Store, "data/v1/"), ("s3://cones", S3Store, ""),
     ("./data", LocalStore, None), ("file:///tmp/x", LocalStore, None)],
)
def test_open_store(url: str, kind: type, where: str | None) -> None:
    store = open_store(url, endpoint_url="http://127.0.0.1:9")
    assert isinstance(store, kind)
    if where is not None:
        assert store.prefix == where  # type: ignore[attr-defined]


@pytest.mark.parametrize("url", ["s3://", "ftp://host/x", "s3:///nobucket"])
def test_open_store_bad_url(url: str) -> None:
    with pytest.raises(StoreError):
        open_store(url)


def test_prefix_keeps_stores_apart(seaweed_endpoint: str) -> None:
    from conftest import new_bucket

    bucket = new_bucket(seaweed_endpoint)
    a = open_store(f"s3://{bucket}/a", seaweed_endpoint)
    b = open_store(f"s3://{bucket}/ab", seaweed_endpoint)
    a.put("k", b"1")
    b.put("k", b"2")
    assert list(a.list()) == ["k"] and a.get("k")[0] == b"1"
    assert list(b.list()) == ["k"] and b.get("k")[0] == b"2"


@pytest.mark.parametrize("durable", [True, False])
def test_local_durable_flag_decides_fsync(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, durable: bool
) -> None:
    """Claims skip the disk flush (a lost claim costs a retry); annotations never do."""
    synced: list[int] = []
    real = os.fsync
    monkeypatch.setattr("conedata.storage.local.os.fsync", lambda fd: (synced.append(fd), real(fd)))
    store = LocalStore(tmp_path)
    store.put("claims/a.json", b"claim", if_none_match=True, durable=durable)
    assert store.get("claims/a.json")[0] == b"claim"
    assert bool(synced) is durable
    with pytest.raises(PreconditionFailed):
        store.put("claims/a.json", b"other", if_none_match=True, durable=durable)


def test_s3_accepts_durable_flag(store: Store) -> None:
    etag = store.put("claims/b.json", b"c", if_none_match=True, durable=False)
    assert store.etag("claims/b.json") == etag


def test_local_symlink_as_the_last_component_is_never_followed(tmp_path: Path) -> None:
    outside = tmp_path / "outside.json"
    outside.write_bytes(b"secret")
    store = LocalStore(tmp_path / "store")
    store.put("annotations/a.json", b"a")
    link = tmp_path / "store/annotations/x.json"
    link.symlink_to(outside)
    with pytest.raises(InvalidKey):
        store.read("annotations/x.json")
    with pytest.raises(InvalidKey):
        store.get("annotations/x.json")
    store.put("annotations/x.json", b"new")  # replaces the link, not its target
    assert outside.read_bytes() == b"secret"
    assert not link.is_symlink() and store.get("annotations/x.json")[0] == b"new"
    link.unlink()
    link.symlink_to(outside)
    store.delete("annotations/x.json")  # removes the link only
    assert outside.read_bytes() == b"secret" and not link.exists()


def test_local_conditional_writes_share_a_bounded_set_of_lock_files(tmp_path: Path) -> None:
    store = LocalStore(tmp_path)
    for i in range(5000):
        etag = store.put(f"claims/c{i}.json", b"x", if_none_match=True, durable=False)
        store.put(f"claims/c{i}.json", b"y", if_match=etag, durable=False)  # takes the lock
    locks = list((tmp_path / ".locks").iterdir())
    assert 0 < len(locks) <= 4096
    with pytest.raises(PreconditionFailed):
        store.put("claims/c7.json", b"y", if_none_match=True)


def test_local_put_after_its_folder_was_removed(tmp_path: Path) -> None:
    store = LocalStore(tmp_path)
    store.put("annotations/a.json", b"a")
    shutil.rmtree(tmp_path / "annotations")
    store.put("annotations/b.json", b"b", if_none_match=True)
    assert store.get("annotations/b.json")[0] == b"b"


def test_local_create_falls_back_to_the_lock_without_hard_links(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = LocalStore(tmp_path)

    def no_links(src: str, dst: str) -> None:
        raise OSError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "link", no_links)
    store.put("claims/a.json", b"a", if_none_match=True)
    with pytest.raises(PreconditionFailed):
        store.put("claims/a.json", b"b", if_none_match=True)
    assert store.get("claims/a.json")[0] == b"a"
    assert not list((tmp_path / ".tmp").iterdir())  # no temp file left behind
