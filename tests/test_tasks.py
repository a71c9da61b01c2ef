"""The crops handed out before the plain queue (app/tasks.py): a crop both gold and in the
overlap set, returned crops after their grace period, and skips across two processes."""

from __future__ import annotations

import json
import time
from collections import Counter
from pathlib import Path

import requests
from api_users import User, team_app
from pipeline_data import annotation, answer, put_crop
from test_claims import _login, fill, serve

from app import skips
from conedata import synth
from conedata.layout import (
    annotation_key,
    gold_answer_key,
    gold_key,
    history_key,
    image_key,
    returned_key,
    second_key,
)
from conedata.schema import parse_annotation
from conedata.storage import LocalStore


def test_a_gold_crop_in_the_overlap_set_is_handed_out_once_per_labeler(
        local_store: LocalStore, tmp_path: Path) -> None:
    crops = list(synth.generate(4, seed=5))
    for c in crops[:3]:
        put_crop(local_store, c, labeler="lara")
    local_store.put(image_key(crops[3].name), crops[3].data)
    g = crops[0]
    local_store.put(gold_key(g.name), parse_annotation(annotation(g)).to_json())
    # Every crop is in the overlap set, and every crop a labeler gets may be gold.
    lena = User(team_app(local_store, tmp_path, OVERLAP=1.0, GOLD_RATE=1.0), "lena")
    handed: Counter[str] = Counter()
    statuses = []
    for _ in range(12):
        got = lena.next()
        if got.status_code == 204:
            break
        image = got.json["image"]
        handed[image] += 1
        statuses.append(lena.put(image, answer(next(c for c in crops if image_key(c.name) ==
                                                    image)), **{"If-None-Match": "*"}).status_code)
    # Each crop once: the gold crop's answer, two second labelings, one first labeling.
    assert handed == {image_key(c.name): 1 for c in crops}, handed
    assert statuses == [201] * 4
    assert local_store.etag(gold_answer_key(g.name, "lena")) is not None
    assert local_store.etag(second_key(g.name)) is None  # gold wins: never a second labeling
    assert all(local_store.etag(second_key(c.name)) for c in crops[1:3])
    assert parse_annotation(local_store.get(annotation_key(crops[3].name))[0]).labeler == "lena"


def test_after_the_grace_a_returned_crop_goes_to_anyone_and_their_save_is_taken(
        local_store: LocalStore, tmp_path: Path) -> None:
    crops = list(synth.generate(3, seed=6))
    for c in crops[:2]:
        put_crop(local_store, c, labeler="lara")
    local_store.put(image_key(crops[2].name), crops[2].data)
    app = team_app(local_store, tmp_path, RETURN_GRACE=1.0, GOLD_RATE=0.0)
    rita, lara, lena = User(app, "rita"), User(app, "lara"), User(app, "lena")
    crop, image = crops[0], image_key(crops[0].name)
    etag = rita.get(image).headers["ETag"].strip('"')
    assert rita.review(image, {"state": "returned", "note": "redo the base"}, etag).status_code == 200
    etag = rita.get(image).headers["ETag"].strip('"')
    # Within the grace it is lara's alone: lena gets the plain queue, and may not save it.
    first = lena.next()
    assert first.status_code == 200 and first.json["image"] == image_key(crops[2].name)
    assert lena.put(image, answer(crop), **{"If-Match": f'"{etag}"'}).status_code == 403
    assert lena.c.delete(f"/api/claims/{first.json['image']}", headers=lena.h()).status_code == 204
    time.sleep(1.1)
    got = lena.next([image_key(crops[2].name)])
    assert got.status_code == 200 and got.json["image"] == image, got.json
    assert got.json["returned"]["note"] == "redo the base" and got.json["etag"] == etag
    saved = lena.put(image, answer(crop), **{"If-Match": f'"{got.json["etag"]}"'})
    assert saved.status_code == 200, saved.json
    ann = parse_annotation(local_store.get(annotation_key(crop.name))[0])
    assert ann.labeler == "lena" and ann.review is None and ann.revision == 3
    assert local_store.etag(returned_key(crop.name)) is None
    assert local_store.etag(history_key(crop.name, 2)) is not None  # lara's, as returned
    # lara's late fix of the version she had is a conflict, not a silent overwrite.
    late = lara.put(image, answer(crop), **{"If-Match": f'"{etag}"'})
    assert late.status_code == 412


def test_a_skipped_crop_does_not_come_back_whichever_of_two_servers_answers(
        tmp_path: Path) -> None:
    store = LocalStore(tmp_path / "store")
    fill(store, 24)
    with serve(str(store.root), workers=1) as a, serve(str(store.root), workers=1) as b:
        ann = requests.Session()
        token = _login(ann, a, "ann")
        handed = []
        for i in range(20):
            # Requests spread over both processes; the skip reaches the one that handed it out,
            # so the other never hears of it but through the labeler's session.
            here = (a, b)[i % 3 % 2]
            r = ann.post(here + "/api/next", json={}, headers={"X-CSRF-Token": token},
                         timeout=30)
            assert r.status_code == 200, r.text
            handed.append(r.json()["image"])
            assert ann.delete(here + f"/api/claims/{handed[-1]}?skip=1",
                              headers={"X-CSRF-Token": token}, timeout=30).status_code == 204
        assert len(set(handed)) == 20, Counter(handed).most_common(4)


def test_the_skips_kept_in_the_session_stay_bounded(local_store: LocalStore,
                                                    tmp_path: Path) -> None:
    from flask import session

    app = team_app(local_store, tmp_path)
    with app.test_request_context():
        for i in range(200):
            skips.remember(f"{i:03d}" + "x" * 200 + ".jpg")
        kept = skips.recent()
        assert kept[-1].startswith("199") and len(kept) == skips.MAX_CHARS // 207
        assert len(json.dumps(session[skips.KEY])) < 2000
        session[skips.KEY] = [["old.jpg", time.time() - skips.KEEP_SECONDS - 1], "junk"]
        assert skips.recent() == []
