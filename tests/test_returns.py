"""The returned-crop markers (`returned/`): kept in step by every write of an annotation, restored
for returns that have none, and what lets a labeler's requests find returned crops without
listing every annotation."""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
from api_users import User, team_app
from pipeline_data import put_crop

from app import tasks
from conedata import clean, synth
from conedata.labels import history, returns
from conedata.labels.review import review_annotation
from conedata.labels.saving import Precondition, save_annotation
from conedata.layout import ANNOTATIONS, RETURNED, annotation_key, image_key, returned_key
from conedata.schema import parse_annotation
from conedata.storage import Store


@pytest.fixture(params=["local_store", "moto_store"])
def store(request: pytest.FixtureRequest) -> Store:
    return request.getfixturevalue(request.param)


@pytest.fixture
def crops(store: Store) -> list[synth.SynthCrop]:
    """Two crops labelled by lara, one unlabelled."""
    made = list(synth.generate(3, seed=4))
    for c in made[:2]:
        put_crop(store, c, labeler="lara")
    store.put(image_key(made[2].name), made[2].data)
    return made


def marked(store: Store) -> set[str]:
    return set(returns.listed(store))


def review(store: Store, name: str, state: str, by: str = "rita") -> None:
    _, etag = store.get(annotation_key(name))
    review_annotation(store, name, {"state": state, "note": "fix the base" if state == "returned"
                                    else None}, by=by, role="reviewer", if_match=etag)


def body(crop: synth.SynthCrop) -> dict[str, Any]:
    return {"status": "labeled", "keypoints": [list(p) for p in crop.keypoints],
            "visibility": list(crop.visibility), "color": crop.color}


def test_a_return_marks_the_crop_and_a_fix_or_an_acceptance_unmarks_it(
        store: Store, crops: list[synth.SynthCrop]) -> None:
    a, b = crops[0].name, crops[1].name
    review(store, a, "returned")
    review(store, b, "returned")
    assert marked(store) == {a, b}
    got = returns.read(store, a)
    assert got is not None and got.labeler == "lara" and abs(got.at - time.time()) < 60
    _, etag = store.get(annotation_key(a))
    save_annotation(store, a, body(crops[0]), labeler="lara", role="labeler",
                    precondition=Precondition(if_match=etag), size=(crops[0].width,
                                                                     crops[0].height))
    review(store, b, "accepted")
    assert marked(store) == set()
    assert parse_annotation(store.get(annotation_key(a))[0]).review is None


def test_clean_requeue_and_a_restored_return_mark_the_crop(store: Store,
                                                           crops: list[synth.SynthCrop]) -> None:
    a, b = crops[0].name, crops[1].name
    got = clean.clean(store, ["labeler:lara"], "requeue")
    assert {i.name for i in got.items} == {a, b} and marked(store) == {a, b}
    review(store, a, "accepted")
    assert marked(store) == {b}
    history.restore(store, image_key(a))  # back to the version clean returned
    assert marked(store) == {a, b}
    assert returns.is_returned(parse_annotation(store.get(annotation_key(a))[0]))


def test_a_marker_is_written_before_the_annotation(store: Store,
                                                   crops: list[synth.SynthCrop]) -> None:
    name = crops[0].name
    order: list[str] = []

    class Recording:
        def __init__(self, inner: Store) -> None:
            self.inner = inner

        def __getattr__(self, attr: str) -> Any:
            return getattr(self.inner, attr)

        def put(self, key: str, data: bytes, **kw: Any) -> str:
            order.append(key.split("/")[0] + "/")
            return self.inner.put(key, data, **kw)

    review(Recording(store), name, "returned")
    assert [k for k in order if k in (RETURNED, ANNOTATIONS)] == [RETURNED, ANNOTATIONS]


class Counting:
    """A store that counts listings by prefix."""

    def __init__(self, inner: Store) -> None:
        self.inner = inner
        self.url = inner.url
        self.listings: Counter[str] = Counter()
        self._lock = threading.Lock()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def entries(self, prefix: str = "") -> Any:
        with self._lock:
            self.listings[prefix] += 1
        return self.inner.entries(prefix)

    def list(self, prefix: str = "", **kw: Any) -> Any:
        with self._lock:
            self.listings[prefix] += 1
        return self.inner.list(prefix, **kw)


def test_labelers_requests_list_returned_not_every_annotation(
        store: Store, crops: list[synth.SynthCrop], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(tasks, "SCAN_SECONDS", 0.0)
    counting = Counting(store)
    lara = User(team_app(counting, tmp_path), "lara")
    first = lara.next()
    assert first.status_code == 200 and first.json["image"] == image_key(crops[2].name)
    deadline = time.monotonic() + 20
    while not counting.listings[ANNOTATIONS]:  # the first look's restore of missing markers
        assert time.monotonic() < deadline
        time.sleep(0.01)
    time.sleep(0.2)
    at_first = counting.listings[ANNOTATIONS]
    review(store, crops[1].name, "returned")
    while (got := lara.next([image_key(crops[2].name)])).status_code == 204:
        assert time.monotonic() < deadline, "the returned crop never reached its labeler"
        time.sleep(0.02)
    assert got.json["image"] == image_key(crops[1].name) and got.json["returned"]
    assert counting.listings[RETURNED] >= 2
    assert counting.listings[ANNOTATIONS] == at_first


def test_a_return_without_a_marker_is_restored_by_the_first_look(
        store: Store, crops: list[synth.SynthCrop], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Written as an older version (or a hand edit) would: the review, and no marker.
    name = crops[0].name
    fields = parse_annotation(store.get(annotation_key(name))[0]).model_dump(mode="json")
    fields.update(review={"state": "returned", "by": "rita",
                          "at": datetime.now(UTC).isoformat(), "note": "redo"}, revision=2)
    store.put(annotation_key(name), parse_annotation(fields).to_json())
    assert marked(store) == set()
    monkeypatch.setattr(tasks, "SCAN_SECONDS", 0.0)
    lara = User(team_app(store, tmp_path), "lara")
    deadline = time.monotonic() + 20
    while "returned" not in (got := lara.next()).json:  # marked in the background, then found
        assert time.monotonic() < deadline, "the return without a marker was never found"
        lara.c.delete(f"/api/claims/{got.json['image']}", headers=lara.h())
        time.sleep(0.02)
    assert got.json["image"] == image_key(name) and got.json["returned"]["note"] == "redo"
    assert marked(store) == {name}


@pytest.mark.parametrize(("age", "kept"), [(10.0, True), (tasks.STALE_MARKER_SECONDS + 60, False)])
def test_a_marker_whose_crop_is_not_returned_is_dropped_once_old(
        store: Store, crops: list[synth.SynthCrop], tmp_path: Path, age: float,
        kept: bool) -> None:
    name = crops[0].name
    at = (datetime.now(UTC) - timedelta(seconds=age)).timestamp()
    store.put(returned_key(name), json.dumps({"labeler": "lara", "at": at}).encode())
    got = User(team_app(store, tmp_path), "lara").next()
    # Not handed out as returned (its annotation is not): she gets the unlabelled crop.
    assert got.status_code == 200 and got.json["image"] == image_key(crops[2].name)
    assert "returned" not in got.json
    assert (name in marked(store)) is kept
