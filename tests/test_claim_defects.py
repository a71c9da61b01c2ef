"""Claims that hold what they promise (issue 24 items 2, 8, 20): every way of taking a claim obeys
the per-labeler cap; a live claim on a returned, gold or overlap crop stays its holder's through
the housekeeping of any process; a saved crop's claim stops counting at the save."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest
import requests
from api_users import User, team_app
from pipeline_data import put_crop
from test_claims import _login, fill, serve

from app.claims import Claim, ClaimQueue, TooManyClaims, claim_key, housekeeping
from app.claims.housekeeping import LEFTOVER_SECONDS, ClaimSweeper
from app.claims.protocol import MAX_LIVE
from conedata import synth
from conedata.labels import overlap
from conedata.labels.review import review_annotation
from conedata.layout import annotation_key, image_key
from conedata.schema import iso
from conedata.storage import LocalStore, Store


def _returned(store: Store, crop: synth.SynthCrop, labeler: str = "lara") -> None:
    """`crop` labelled by `labeler` and sent back by rita."""
    put_crop(store, crop, labeler=labeler, revision=1)
    etag = store.etag(annotation_key(crop.name))
    review_annotation(store, crop.name, {"state": "returned", "note": "base points too high"},
                      by="rita", role="reviewer", if_match=etag)


def _body(ann: dict[str, Any]) -> dict[str, Any]:
    return {k: ann[k] for k in ("status", "color", "visibility", "keypoints")}


def _holder(store: Store, image: str) -> str | None:
    claim = ClaimQueue(store).current(image.removeprefix("cone_img/"))
    return claim.labeler if claim is not None and claim.live() else None


# --- item 2: the cap holds for PUT /api/claims and for app.tasks's claims ---------------------


def test_claiming_by_put_obeys_the_cap_on_two_servers(tmp_path: Path) -> None:
    store = LocalStore(tmp_path / "store")
    names = fill(store, 30)
    with serve(str(tmp_path / "store"), workers=1) as a, serve(str(tmp_path / "store"),
                                                              workers=1) as b:
        hog, ann = requests.Session(), requests.Session()
        tokens = {a: _login(hog, a, "hog")}
        tokens[b] = tokens[a]  # one cookie, signed with the same key, good on both
        t_ann = _login(ann, b, "ann")
        answers: list[tuple[str, int, str]] = []
        for i, name in enumerate(names):  # every crop, alternately through either server
            url = (a, b)[i % 2]
            r = hog.put(f"{url}/api/claims/cone_img/{name}", headers={"X-CSRF-Token": tokens[url]},
                        timeout=30)
            answers.append((name, r.status_code, r.json().get("message", "")))
        took = [n for n, status, _ in answers if status == 200]
        # One labeler holds at most MAX_LIVE claims per server process (2 here).
        assert len(took) == 2 * MAX_LIVE, answers
        assert all(status == 429 and "save or skip one first" in msg
                   for _, status, msg in answers if status != 200), answers
        assert sorted(n for n in names if _holder(store, f"cone_img/{n}") == "hog") == took
        # Everyone else still gets work...
        r = ann.post(b + "/api/next", json={}, headers={"X-CSRF-Token": t_ann}, timeout=30)
        assert r.status_code == 200 and r.json()["image"].removeprefix("cone_img/") not in took
        # ...and renewing a claim one holds is no new claim, on either server.
        for url in (a, b):
            r = hog.put(f"{url}/api/claims/cone_img/{took[0]}",
                        headers={"X-CSRF-Token": tokens[url]}, timeout=30)
            assert r.status_code == 200, r.text


def test_returned_crops_handed_out_by_next_obey_the_cap(local_store: LocalStore,
                                                         tmp_path: Path) -> None:
    crops = list(synth.generate(MAX_LIVE + 2, seed=31))
    for c in crops:
        _returned(local_store, c)
    lara = User(team_app(local_store, tmp_path), "lara")
    held: list[str] = []
    for _ in range(MAX_LIVE):
        r = lara.next(held)
        assert r.status_code == 200 and "returned" in r.json, r.json
        held.append(r.json["image"])
    r = lara.next(held)
    assert r.status_code == 429 and "save or skip one first" in r.json["message"], r.json
    # A save ends one of them: the next returned crop comes.
    ann = lara.get(held[0])
    assert lara.put(held[0], _body(ann.json), **{"If-Match": ann.headers["ETag"]}).status_code == 200
    r = lara.next(held)
    assert r.status_code == 200 and r.json["image"] not in held


def test_task_claims_count_and_only_bare_ones_are_resumed(local_store: LocalStore) -> None:
    gold_like, returned = synth.generate(2, seed=71)
    put_crop(local_store, gold_like, labeler="cleo", revision=1)
    _returned(local_store, returned)
    plain = fill(local_store, 4)
    q = ClaimQueue(local_store)
    for name in (gold_like.name, returned.name):  # as app.tasks claims them
        assert q.renew(name, "lara") is not None
    # A reloaded page (it holds nothing) gets the gold or overlap crop back as it was handed,
    # bare; the returned one comes back through app.tasks, with its note, not from here.
    got = q.next("lara")
    assert got is not None and got.name == gold_like.name
    got = q.next("lara", exclude={image_key(gold_like.name)})
    assert got is not None and got.name == plain[0]
    # Both count: two more make five, and the sixth is refused, by next and by renew alike.
    held = {image_key(n) for n in (gold_like.name, returned.name, plain[0])}
    for _ in range(2):
        got = q.next("lara", exclude=held)
        assert got is not None
        held.add(got.image)
    with pytest.raises(TooManyClaims):
        q.next("lara", exclude=held)
    with pytest.raises(TooManyClaims):
        q.renew(plain[-1], "lara")
    assert q.renew(returned.name, "lara") is not None  # renewing her own is no new claim


# --- item 8: housekeeping keeps a live claim on a crop that has an annotation ------------------


def test_a_live_claim_on_a_returned_or_overlap_crop_survives_the_sweep(local_store: LocalStore,
                                                                       tmp_path: Path) -> None:
    returned, second = synth.generate(2, seed=41)
    _returned(local_store, returned)  # lara's, sent back: anyone's at once (no grace)
    put_crop(local_store, second, labeler="cleo", revision=1)  # in the overlap set (all crops)
    config = {"OVERLAP": 1.0, "GOLD_RATE": 0.0, "RETURN_GRACE": 0.0}
    a, b = team_app(local_store, tmp_path, **config), team_app(local_store, tmp_path, **config)
    lara, lena = User(a, "lara"), User(b, "lena")
    r = lara.next()
    assert r.status_code == 200 and r.json["image"] == image_key(returned.name), r.json
    r = lara.next([image_key(returned.name)])
    assert r.status_code == 200 and r.json["image"] == image_key(second.name), r.json
    # The other process sweeps claims/ (any number of times): lara's claims stay hers...
    for _ in range(2):
        got = ClaimSweeper(local_store, b.extensions["claims"]).sweep()
        assert (got.saved, got.expired) == ([], []), got
    assert _holder(local_store, image_key(returned.name)) == "lara"
    assert _holder(local_store, image_key(second.name)) == "lara"
    # ...so nobody else is handed either crop while she has it.
    assert lena.next().status_code == 204
    # Once she lets one go, it is someone else's to take, and a sweep keeps that claim too.
    assert lara.c.delete(f"/api/claims/{image_key(second.name)}",
                         headers=lara.h()).status_code == 204
    r = lena.next()
    assert r.status_code == 200 and r.json["image"] == image_key(second.name), r.json
    ClaimSweeper(local_store, a.extensions["claims"]).sweep()
    assert _holder(local_store, image_key(second.name)) == "lena"
    # An expired one goes, as any expired claim does (swept by a third process).
    got = ClaimSweeper(local_store, ClaimQueue(local_store)).sweep(now=time.time() + 3600)
    assert sorted(got.expired) == sorted([returned.name, second.name]), got
    assert list(local_store.list("claims/")) == []


def test_overlap_crops_stay_with_their_labeler_through_the_sweeps_of_two_servers(
        tmp_path: Path) -> None:
    store = LocalStore(tmp_path / "store")
    crops = list(synth.generate(6, seed=61))
    for c in crops:
        put_crop(store, c, labeler="cleo", revision=1)  # each to be labelled again, blind
    url, overlap_on = str(tmp_path / "store"), ("--overlap", "1")
    with serve(url, workers=1, extra=overlap_on) as a, serve(url, workers=1,
                                                             extra=overlap_on) as b:
        lara, lena = requests.Session(), requests.Session()
        t_lara, t_lena = _login(lara, a, "lara"), _login(lena, b, "lena")
        held: list[str] = []
        for _ in range(3):
            r = lara.post(a + "/api/next", json={"exclude": held},
                          headers={"X-CSRF-Token": t_lara}, timeout=30)
            assert r.status_code == 200, r.text
            held.append(r.json()["image"])
        # Each server process has swept claims/ at least once by now.
        time.sleep(housekeeping.SWEEP_SECONDS * 1.5 + 0.5)
        assert [_holder(store, image) for image in held] == ["lara"] * 3
        got: list[str] = []
        while len(got) <= len(crops):
            r = lena.post(b + "/api/next", json={"exclude": got},
                          headers={"X-CSRF-Token": t_lena}, timeout=30)
            if r.status_code == 204:
                break
            assert r.status_code == 200, r.text
            got.append(r.json()["image"])
        # lena gets the three crops nobody holds, never one of lara's.
        assert sorted(got + held) == sorted(image_key(c.name) for c in crops), (got, held)


def test_the_sweep_leaves_a_just_ended_claim_to_the_saving_process(local_store: LocalStore) -> None:
    names = fill(local_store, 2)
    now = time.time()
    for n in names:
        local_store.put(claim_key(n), Claim(n, "gone", now, now + 600).to_json())
    # Saved by the claim's holder a second after claiming (names[0]); a claim made after the
    # labeler's older save (names[1], a returned crop claimed again) is not ended by it.
    for n, at in ((names[0], now + 1), (names[1], now - 100)):
        local_store.put(annotation_key(n), json.dumps({
            "status": "rejected", "reject_reason": "blurry", "labeler": "gone",
            "updated_at": iso(at)}).encode())
    q = ClaimQueue(local_store)
    got = ClaimSweeper(local_store, q).sweep(now=now + 2)  # the saver's cleaner is due
    assert (got.saved, got.expired) == ([], [])
    got = ClaimSweeper(local_store, ClaimQueue(local_store)).sweep(
        now=now + 2 + LEFTOVER_SECONDS)  # the saver died before its cleaner ran
    assert got.saved == [names[0]]
    assert [k for k in local_store.list("claims/")] == [claim_key(names[1])]


def test_a_save_under_an_expired_claim_leaves_the_claim_taken_over_since(
        local_store: LocalStore) -> None:
    fill(local_store, 1)
    mine = ClaimQueue(local_store, ttl=0.2, background_release=True)  # a served process
    lara = mine.next("lara")
    assert lara is not None
    time.sleep(0.3)  # she took her time: the claim expired, and lena took the crop over
    lena = ClaimQueue(local_store).next("lena")
    assert lena is not None and lena.name == lara.name
    local_store.put(annotation_key(lara.name), b"{}")  # (a gold answer, say: saved elsewhere)
    mine.saved(lara.name, lara)
    time.sleep(housekeeping.CLEAN_PAUSE + 0.5)  # the cleaner has run
    assert _holder(local_store, image_key(lara.name)) == "lena"


# --- item 20: a saved crop's claim stops counting at the save --------------------------------


def test_a_reviewer_can_edit_at_once_after_the_labelers_save_through_another_process(
        local_store: LocalStore, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The cleaner deletes the claims of saved crops later, in batches: make "later" long.
    monkeypatch.setattr(housekeeping, "CLEAN_PAUSE", 2.0)
    returned, second, plain = synth.generate(3, seed=51)
    _returned(local_store, returned)
    put_crop(local_store, second, labeler="cleo", revision=1)  # to be labelled again, blind
    local_store.put(image_key(plain.name), plain.data)
    config = {"OVERLAP": 1.0, "GOLD_RATE": 0.0}
    a = team_app(local_store, tmp_path, CLAIM_AHEAD=True, **config)  # served: the cleaner runs
    b = team_app(local_store, tmp_path, **config)
    lara, rita = User(a, "lara"), User(b, "rita")
    image = image_key(returned.name)
    assert lara.next().json["image"] == image
    # While she relabels her returned crop, her claim counts (her save from before does not
    # end the claim she took since).
    shown = rita.get(image)
    r = rita.put(image, _body(shown.json), **{"If-Match": shown.headers["ETag"]})
    assert r.status_code == 409 and r.json["claimed_by"] == "lara", r.json
    r = lara.put(image, _body(shown.json), **{"If-Match": shown.headers["ETag"]})
    assert r.status_code == 200, r.json
    # Her save ended it: the reviewer's edit through the other process goes through at once.
    shown = rita.get(image)
    body = _body(shown.json)
    body["keypoints"][0][0] += 0.5
    r = rita.put(image, body, **{"If-Match": shown.headers["ETag"]})
    assert r.status_code == 200, r.json
    assert r.json["annotation"]["labeler"] == "lara" and r.json["annotation"]["edited_by"] == "rita"
    # The same for her second labeling of an overlap crop (stored apart from the annotation),
    # and for a first save of a crop from the plain queue.
    for crop in (second, plain):
        r = lara.next([image, image_key(second.name)][:1 if crop is second else 2])
        assert r.status_code == 200 and r.json["image"] == image_key(crop.name), r.json
        body = {"status": "labeled", "color": crop.color, "visibility": list(crop.visibility),
                "keypoints": [[round(x, 3), round(y, 3)] for x, y in crop.keypoints]}
        assert lara.put(image_key(crop.name), body, **{"If-None-Match": "*"}).status_code == 201
        shown = rita.get(image_key(crop.name))
        r = rita.put(image_key(crop.name), _body(shown.json),
                     **{"If-Match": shown.headers["ETag"]})
        assert r.status_code == 200, (crop.name, r.json)
    kept = overlap.read_second(local_store, second.name)
    assert kept is not None and kept[0].labeler == "lara"
    assert _holder(local_store, image_key(plain.name)) == "lara"  # its file is still there...
    deadline = time.monotonic() + 15
    while list(local_store.list("claims/")) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert list(local_store.list("claims/")) == []  # ...until the cleaner deletes it
