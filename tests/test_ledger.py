"""The on-disk ledger behind a build's listing, duplicates and groups."""

from __future__ import annotations

import json
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pipeline_data import good_store

from conedata import build, validate
from conedata.ledger import Ledger
from conedata.storage import LocalStore, S3Store, StoreUnavailable, s3_client


def _reference(images: set[str], annotated: set[str]) -> tuple[list[str], dict[str, str]]:
    """The rule as it was written in memory: sorted names; a name collides with the first
    earlier annotated image that has its stem."""
    names, stems, collisions = sorted(annotated), {}, {}
    for name in names:
        if name in images:
            stem = name.rsplit(".", 1)[0]
            if stem in stems:
                collisions[name] = stems[stem]
            stems.setdefault(stem, name)
    return names, collisions


NAME = st.builds(lambda stem, ext: stem + ext,
                 st.text(alphabet="a.-_Z0é\u4e2d", min_size=1, max_size=6),
                 st.sampled_from([".jpg", ".png", ".jpeg", ""]))


@settings(max_examples=200, deadline=None)
@given(images=st.sets(NAME, max_size=12), annotated=st.sets(NAME, max_size=12))
def test_order_and_collisions_are_the_in_memory_rule(images: set[str], annotated: set[str]) -> None:
    ledger = Ledger()
    ledger.add_images((n, len(n)) for n in sorted(images))
    ledger.add_annotations(sorted(annotated, reverse=True))  # the order they come in is no matter
    rows = list(ledger.annotated())
    names, collisions = _reference(images, annotated)
    assert [r.name for r in rows] == names
    assert {r.name: r.collides_with for r in rows if r.collides_with} == collisions
    assert [r.has_image for r in rows] == [n in images for n in names]
    assert list(ledger.images()) == [(n, len(n)) for n in sorted(images)]
    assert list(ledger.unlabelled()) == sorted(images - annotated)


@pytest.mark.parametrize("names", [
    ["a.jpg", "a.jpg-1.png", "a.jpg.png"],  # "-" sorts before "." but after the shorter name
    ["Z.jpg", "a.jpg", "é.jpg", "\u4e2d.png"],  # code point order, as sorted() and S3 agree
])
def test_annotated_comes_in_sorted_order(names: list[str]) -> None:
    ledger = Ledger()
    ledger.add_annotations(reversed(names))
    assert [r.name for r in ledger.annotated()] == sorted(names)


def test_the_first_name_keeps_the_digest_across_transactions() -> None:
    ledger = Ledger()
    with ledger.transaction():
        assert ledger.first_with([(b"d1", "a.jpg")]) == ["a.jpg"]
        assert ledger.first_with([(b"d1", "b.jpg")]) == ["a.jpg"]
    assert ledger.first_with([(b"d1", "c.jpg")]) == ["a.jpg"]
    assert ledger.first_with([("d2", "c.jpg")]) == ["c.jpg"]  # a hex digest as text works too
    dups = validate.Duplicates(ledger)
    again = dups.see("d.jpg", b"d1")
    assert again is not None and "cone_img/a.jpg" in again.message
    assert dups.see("a.jpg", b"d1") is None


@pytest.mark.parametrize("with_ledger", [True, False])
def test_a_batch_keeps_the_first_of_its_own_duplicates_in_order(with_ledger: bool) -> None:
    dups = validate.Duplicates(Ledger() if with_ledger else None)
    assert dups.see("z.jpg", b"old") is None
    # 1,200 crops (more than one lookup's worth of parameters), every third a repeat
    crops = [(f"c{i:04d}.jpg", b"d%d" % (i // 3)) for i in range(1200)] + [("y.jpg", b"old")]
    found = dups.see_all(crops)
    assert [p is None for p in found[:6]] == [True, False, False, True, False, False]
    assert found[1] is not None and found[1].key == "cone_img/c0001.jpg"
    assert "same bytes as cone_img/c0000.jpg" in found[1].message
    assert sum(p is None for p in found) == 400
    assert found[-1] is not None and "cone_img/z.jpg" in found[-1].message


def test_a_failed_transaction_leaves_nothing() -> None:
    ledger = Ledger()
    with pytest.raises(RuntimeError), ledger.transaction():
        ledger.first_with([(b"d1", "a.jpg")])
        raise RuntimeError("the chunk failed")
    assert ledger.first_with([(b"d1", "b.jpg")]) == ["b.jpg"]


def test_a_listing_that_fails_midway_adds_nothing() -> None:
    def entries() -> Iterator[tuple[str, int]]:
        yield "a.jpg", 1
        raise StoreUnavailable("the endpoint went away")

    ledger = Ledger()
    with pytest.raises(StoreUnavailable):
        ledger.add_images(entries())
    assert list(ledger.images()) == []


def test_groups_are_counted_once_per_split() -> None:
    ledger = Ledger()
    ledger.add_groups([("train", "f1"), ("train", "f2"), ("val", "f3")])
    ledger.add_groups([("train", "f1"), ("test", "f4")])
    assert ledger.group_counts() == {"test": 1, "train": 2, "val": 1}


def test_the_build_leaves_no_ledger_behind(tmp_path: Path) -> None:
    store = LocalStore(tmp_path / "store")
    good_store(store, count=3)
    summary = build.build(store, tmp_path / "rel", build.BuildConfig(size=32), workers=1)
    assert sum(summary.crops.values()) == 3 and sum(summary.groups.values()) >= 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rel", "store"]
    with socket.socket() as s:  # a port nobody listens on: the listing fails
        s.bind(("127.0.0.1", 0))
        dead = S3Store(s3_client(f"http://127.0.0.1:{s.getsockname()[1]}"), "cones", "ds")
    with pytest.raises(StoreUnavailable):
        build.build(dead, tmp_path / "rel2", build.BuildConfig(size=32), workers=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rel", "store"]


def test_many_unlabelled_crops_are_all_in_the_release_report(tmp_path: Path) -> None:
    store = LocalStore(tmp_path / "store")
    crops = good_store(store, count=3)
    for i in range(40):
        store.put(f"cone_img/new_{i:03d}.jpg", crops[0].data)
    build.build(store, tmp_path / "rel", build.BuildConfig(size=32), workers=1)
    rep = json.loads((tmp_path / "rel" / "validation.json").read_text())
    assert rep["reasons"]["unlabelled"]["count"] == 40
    keys = [(p["key"], p["reason"]) for p in rep["problems"]]
    assert keys == sorted(keys) and len(keys) == sum(r["count"] for r in rep["reasons"].values())
    assert [k for k, r in keys if r == "unlabelled"] == [f"cone_img/new_{i:03d}.jpg" for i in range(40)]


def _odd_store(root: Path) -> LocalStore:
    """Collisions, a stray file, an unlabelled image and a crop record."""
    store = LocalStore(root)
    for name in ("a.jpg", "a.png", "b.jpg", "c.jpg", "d e,f.jpg"):
        store.put(f"cone_img/{name}", b"x")
    for name in ("a.jpg", "a.png", "b.jpg", "d e,f.jpg", "gone.jpg"):
        store.put(f"annotations/{name}.json", b"{}")
    store.put("annotations/notes.txt", b"stray")
    store.put("crops/b.jpg.json", b"{}")
    return store


def _contents(ledger: Ledger) -> tuple[list[object], ...]:
    return (list(ledger.annotated()), list(ledger.images()), list(ledger.metas()),
            list(ledger.problems()))
