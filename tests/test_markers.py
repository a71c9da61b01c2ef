"""Issue 28 item 5: the crops awaiting a second labeling have a marker each (`second-due/`), and a
fix carries its `last_return`, so neither the overlap crops nor review's fixed crops need a
listing of every annotation or of `history/`; an older store is marked once, and says so."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest
from api_users import User, team_app
from pipeline_data import answer, put_crop

from app.index import AnnotationIndex
from conedata import synth
from conedata.labels import returns
from conedata.layout import (
    MARKERS_DONE,
    annotation_key,
    image_key,
    returned_key,
    second_due_key,
    second_key,
)
from conedata.schema import parse_annotation
from conedata.storage import LocalStore


def no_full_read(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Make a read of every annotation fail the test (it is what the markers spare)."""
    calls: list[str] = []

    def records(self: AnnotationIndex) -> Any:
        calls.append("records")
        raise AssertionError("read every annotation")

    monkeypatch.setattr(AnnotationIndex, "records", records)
    return calls


def test_an_overlap_crop_is_found_by_its_marker_and_loses_it_at_its_second_labeling(
        local_store: LocalStore, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    crops = list(synth.generate(2, seed=11))
    for c in crops:
        local_store.put(image_key(c.name), c.data)
    returns.record_marked(local_store, {"overlap": 1.0})  # a store with its markers made
    no_full_read(monkeypatch)
    app = team_app(local_store, tmp_path, OVERLAP=1.0, GOLD_RATE=0.0)
    lara, lena = User(app, "lara"), User(app, "lena")
    got = lara.next()
    crop = next(c for c in crops if image_key(c.name) == got.json["image"])
    assert lara.put(got.json["image"], answer(crop), **{"If-None-Match": "*"}).status_code == 201
    due = json.loads(local_store.get(second_due_key(crop.name))[0])
    assert due["labeler"] == "lara"
    app.extensions["tasks"]._overlap._at = 0.0  # the 30 s listing of second-due/, due now
    app.extensions["tasks"]._overlap._value = None
    second = lena.next()
    assert second.json["image"] == image_key(crop.name)  # before the plain queue's crop
    assert lena.put(second.json["image"], answer(crop), **{"If-None-Match": "*"}).status_code == 201
    assert local_store.etag(second_key(crop.name)) is not None
    assert local_store.etag(second_due_key(crop.name)) is None
    assert parse_annotation(local_store.get(annotation_key(crop.name))[0]).labeler == "lara"


def test_an_older_store_is_marked_once_and_says_so(local_store: LocalStore, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    crops = list(synth.generate(4, seed=12))
    for c in crops[:3]:  # labelled by a version without markers
        put_crop(local_store, c, labeler="lara")
    returned = crops[2]
    fields = json.loads(local_store.get(annotation_key(returned.name))[0])
    fields.update(review={"state": "returned", "by": "rita", "at": "2026-01-01T00:00:00Z",
                          "note": "redo"}, revision=2)
    local_store.put(annotation_key(returned.name), parse_annotation(fields).to_json())
    local_store.put(image_key(crops[3].name), crops[3].data)
    app = team_app(local_store, tmp_path, OVERLAP=1.0, GOLD_RATE=0.0)
    assert User(app, "lena").next().status_code == 200
    deadline = time.monotonic() + 20
    while local_store.etag(MARKERS_DONE) is None:
        assert time.monotonic() < deadline, "the one-time marking never finished"
        time.sleep(0.05)
    assert all(local_store.etag(second_due_key(c.name)) for c in crops[:2])
    assert local_store.etag(returned_key(returned.name)) is not None
    # A later process finds the record and reads no annotation for markers.
    calls = no_full_read(monkeypatch)
    later = team_app(local_store, tmp_path, OVERLAP=1.0, GOLD_RATE=0.0)
    got = User(later, "lena").next()
    assert got.status_code == 200 and got.json["image"] in {image_key(c.name) for c in crops}
    time.sleep(0.3)  # the background look, had it started one
    assert calls == []


def test_a_fix_carries_its_last_return_and_review_needs_no_history_listing(
        local_store: LocalStore, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    crops = list(synth.generate(2, seed=13))
    for c in crops:
        put_crop(local_store, c, labeler="lara", revision=1)
    app = team_app(local_store, tmp_path)
    rita, lara = User(app, "rita"), User(app, "lara")
    crop = crops[0]
    image = image_key(crop.name)
    r = rita.review(image, {"state": "returned", "note": "point 6 is off"},
                    rita.get(image).headers["ETag"])
    assert r.status_code == 200
    got = lara.next()
    while got.json["image"] != image:
        lara.c.delete(f"/api/claims/{got.json['image']}", headers=lara.h())
        got = lara.next()
    before = rita.get(image).json
    body = {k: before[k] for k in ("status", "keypoints", "visibility", "color")}
    body["keypoints"] = [*before["keypoints"][:5], [before["keypoints"][5][0] - 1.5,
                                                    before["keypoints"][5][1]]]
    body["last_return"] = {"revision": 1, "by": "nobody", "at": "2020-01-01T00:00:00Z"}
    assert lara.put(image, body, **{"If-Match": f'"{got.json["etag"]}"'}).status_code == 200
    stored = json.loads(app.config["STORE"].get(annotation_key(crop.name))[0])
    assert stored["last_return"]["by"] == "rita"  # the writer's, never the body's
    assert stored["last_return"]["revision"] == 2 and stored["last_return"]["note"] == "point 6 is off"
    store = app.config["STORE"]
    listing = store.list

    def no_history(prefix: str, *a: Any, **k: Any) -> Any:
        assert not prefix.startswith("history"), "listed history/"
        return listing(prefix, *a, **k)

    monkeypatch.setattr(store, "list", no_history)
    fresh = User(team_app(store, tmp_path), "rita")
    items = fresh.c.get("/api/annotations?review=fixed").json["items"]
    assert [i["name"] for i in items] == [crop.name]
    assert items[0]["last_return"]["keypoints"] == before["keypoints"]
