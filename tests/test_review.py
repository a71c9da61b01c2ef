"""Review states through the API: accept, return with a note, conflicts, roles, the returned crop's
way back to its labeler, and a reviewer's edit that keeps the labeler's name."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from api_users import User, team_app
from pipeline_data import annotation, good_store, put_crop

from app import tasks
from app.refreshed import Refreshed
from conedata import layout, synth
from conedata.layout import annotation_key, image_key
from conedata.schema import REVIEW_NOTE_MAX, parse_annotation
from conedata.storage import LocalStore, Store, StoreUnavailable


@pytest.fixture(params=["local_store", "moto_store"])
def review_store(request: pytest.FixtureRequest) -> Store:
    return request.getfixturevalue(request.param)


@pytest.fixture
def labelled(review_store: Store) -> list[synth.SynthCrop]:
    """Three crops labelled by lara, one by lena, and one left to label."""
    crops = list(synth.generate(5, seed=11))
    for i, c in enumerate(crops[:4]):
        put_crop(review_store, c, labeler="lena" if i == 3 else "lara", revision=1)
    review_store.put(image_key(crops[4].name), crops[4].data)
    return crops


@pytest.fixture
def app(review_store: Store, labelled: Any, tmp_path: Path) -> Any:
    return team_app(review_store, tmp_path)


def image(crop: synth.SynthCrop) -> str:
    return image_key(crop.name)


def test_accept_keeps_the_labeler_and_answers_with_the_new_etag(app, review_store, labelled) -> None:
    rita = User(app, "rita")
    crop = labelled[0]
    shown = rita.get(image(crop))
    before = review_store.get(annotation_key(crop.name))[0]
    r = rita.review(image(crop), {"state": "accepted"}, shown.headers["ETag"])
    assert r.status_code == 200, r.json
    assert r.headers["ETag"] == f'"{r.json["etag"]}"' != shown.headers["ETag"]
    now = rita.get(image(crop))
    assert now.headers["ETag"] == r.headers["ETag"]
    got = now.json
    assert got["labeler"] == "lara" and got["revision"] == 2
    assert got["review"]["state"] == "accepted" and got["review"]["by"] == "rita"
    assert got["review"]["note"] is None and got["keypoints"] == shown.json["keypoints"]
    assert review_store.get(layout.history_key(crop.name, 1))[0] == before


def test_a_return_needs_a_note_of_bounded_size(app, labelled) -> None:
    rita = User(app, "rita")
    crop = labelled[0]
    etag = rita.get(image(crop)).headers["ETag"]
    for body, words in (({"state": "returned"}, "needs a note"),
                        ({"state": "returned", "note": "   "}, "needs a note"),
                        ({"state": "returned", "note": "x" * (REVIEW_NOTE_MAX + 1)},
                         f"at most {REVIEW_NOTE_MAX}"),
                        ({"state": "maybe"}, "state must be"),
                        (["accepted"], "JSON object")):
        r = rita.review(image(crop), body, etag)
        assert r.status_code == 400 and words in r.json["message"], (body, r.json)
    assert rita.get(image(crop)).headers["ETag"] == etag  # nothing was written
    r = rita.review(image(crop), {"state": "returned", "note": "x" * REVIEW_NOTE_MAX}, etag)
    assert r.status_code == 200


def test_a_stale_etag_gets_412_with_the_current_version(app, labelled) -> None:
    rita = User(app, "rita")
    crop = labelled[1]
    old = rita.get(image(crop)).headers["ETag"]
    first = rita.review(image(crop), {"state": "returned", "note": "stripe top too high"}, old)
    assert first.status_code == 200
    r = rita.review(image(crop), {"state": "accepted"}, old)
    assert r.status_code == 412
    assert r.json["current"]["review"]["note"] == "stripe top too high"
    assert r.headers["ETag"] == first.headers["ETag"] == f'"{r.json["etag"]}"'
    assert rita.review(image(crop), {"state": "accepted"}, None).status_code == 428
    assert rita.review("cone_img/nothing.jpg", {"state": "accepted"}, old).status_code == 404


def test_a_labeler_may_not_review(app, labelled) -> None:
    lara = User(app, "lara")
    crop = labelled[0]
    etag = lara.get(image(crop)).headers["ETag"]
    r = lara.review(image(crop), {"state": "accepted"}, etag)
    assert r.status_code == 403 and "only reviewers" in r.json["message"]
    assert lara.get(image(crop)).json.get("review") is None


def test_review_filter_lists_by_state(app, labelled) -> None:
    rita = User(app, "rita")
    a, b = labelled[0], labelled[1]
    rita.review(image(a), {"state": "accepted"}, rita.get(image(a)).headers["ETag"])
    rita.review(image(b), {"state": "returned", "note": "L/R swapped"},
                rita.get(image(b)).headers["ETag"])

    def names(q: str) -> set[str]:
        r = rita.c.get(f"/api/annotations?review={q}")
        assert r.status_code == 200, r.json
        return {i["name"] for i in r.json["items"]}

    assert names("accepted") == {a.name} and names("returned") == {b.name}
    assert names("none") == {labelled[2].name, labelled[3].name}
    assert rita.c.get("/api/annotations?review=later").status_code == 400


def test_a_returned_crop_goes_back_to_its_labeler_with_note_and_points(app, labelled) -> None:
    rita, lara, lena = User(app, "rita"), User(app, "lara"), User(app, "lena")
    crop = labelled[2]
    rita.review(image(crop), {"state": "returned", "note": "base_right is off the cone"},
                rita.get(image(crop)).headers["ETag"])
    other = lena.next()  # not hers: she gets the unlabelled crop, not the returned one
    assert other.status_code == 200 and other.json["image"] == image(labelled[4])
    assert "returned" not in other.json
    got = lara.next()
    assert got.status_code == 200 and got.json["image"] == image(crop)
    assert got.json["returned"]["note"] == "base_right is off the cone"
    assert got.json["annotation"]["keypoints"] == annotation(crop)["keypoints"]
    fixed = dict(annotation(crop))
    fixed["keypoints"][5] = [fixed["keypoints"][5][0] - 1.5, fixed["keypoints"][5][1]]
    body = {k: fixed[k] for k in ("status", "keypoints", "visibility", "color")}
    saved = lara.put(image(crop), body, **{"If-Match": f'"{got.json["etag"]}"'})
    assert saved.status_code == 200, saved.json
    assert saved.json["annotation"]["review"] is None and saved.json["annotation"]["labeler"] == "lara"
    assert lara.next().status_code == 204  # fixed: not returned again (lena holds the last crop)
    r = rita.review(image(crop), {"state": "accepted"}, saved.headers["ETag"])
    assert r.status_code == 200 and r.json["annotation"]["review"]["state"] == "accepted"


def test_after_the_grace_anyone_may_fix_a_returned_crop(review_store, labelled, tmp_path) -> None:
    app = team_app(review_store, tmp_path, RETURN_GRACE=0.0)
    rita, lena = User(app, "rita"), User(app, "lena")
    crop = labelled[0]
    rita.review(image(crop), {"state": "returned", "note": "redo"}, rita.get(image(crop)).headers["ETag"])
    assert lena.next().json["image"] == image(crop)


def test_a_crop_returned_through_another_process_reaches_its_labeler_a_scan_later(
        review_store, labelled, tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(tasks, "SCAN_SECONDS", 0.0)
    here, there = team_app(review_store, tmp_path), team_app(review_store, tmp_path)
    here.extensions["index"].max_age = 0.0
    lara, rita = User(here, "lara"), User(there, "rita")
    first = lara.next()  # this process has scanned: nothing returned yet
    assert first.status_code == 200 and first.json["image"] == image(labelled[4])
    crop = labelled[1]
    r = rita.review(image(crop), {"state": "returned", "note": "stripe"},
                    rita.get(image(crop)).headers["ETag"])
    assert r.status_code == 200
    deadline = time.monotonic() + 20
    while (got := lara.next([image(labelled[4])])).status_code == 204:
        assert time.monotonic() < deadline, "the returned crop never reached its labeler"
        time.sleep(0.05)
    assert got.json["image"] == image(crop) and got.json["returned"]["note"] == "stripe"


def test_a_stale_value_is_answered_at_once_and_refreshed_once(caplog) -> None:
    calls: list[int] = []
    gate = threading.Event()
    fail = False

    def compute() -> int:
        calls.append(1)
        if len(calls) > 1:
            assert gate.wait(10)
        if fail:
            raise StoreUnavailable("store down")
        return len(calls)

    value = Refreshed(compute, 0.0, "test value")
    assert value.get() == 1  # the first caller computes it
    started = time.monotonic()
    assert [value.get() for _ in range(20)] == [1] * 20  # stale: answered from the last value
    assert time.monotonic() - started < 1
    deadline = time.monotonic() + 10
    while len(calls) < 2:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    time.sleep(0.1)
    assert len(calls) == 2  # one background refresh, however many callers found it stale
    value.change(lambda v: v + 100)  # a change made in this process shows at once
    assert value.get() == 101
    gate.set()
    while value.get() in (1, 101):
        assert time.monotonic() < deadline
        time.sleep(0.01)
    fail = True
    with caplog.at_level(logging.WARNING, logger="conedata.app"):
        while "could not refresh the test value: store down" not in caplog.text:
            value.get()
            assert time.monotonic() < deadline
            time.sleep(0.01)
    kept = value.get()
    time.sleep(0.05)
    assert value.get() == kept >= 2  # the last good value stays while the store is down


def test_a_reviewers_edit_keeps_the_labelers_name(app, labelled, review_store) -> None:
    rita, lara = User(app, "rita"), User(app, "lara")
    crop = labelled[0]
    shown = rita.get(image(crop))
    body = {k: shown.json[k] for k in ("status", "keypoints", "visibility", "color")}
    body["keypoints"][1] = [body["keypoints"][1][0] + 3.0, body["keypoints"][1][1] + 4.0]
    r = rita.put(image(crop), body, **{"If-Match": shown.headers["ETag"]})
    assert r.status_code == 200, r.json
    ann = parse_annotation(review_store.get(annotation_key(crop.name))[0])
    assert ann.labeler == "lara" and ann.edited_by == "rita"
    assert ann.edit_px == [0.0, 5.0, 0.0, 0.0, 0.0, 0.0]
    progress = rita.c.get("/api/progress").json
    assert {row["labeler"] for row in progress["labelers"]} == {"lara", "lena"}
    # The labeler cannot edit another labeler's crop: a clear 403, and the file is unchanged.
    other = labelled[3]
    seen = lara.get(image(other))
    r = lara.put(image(other), {k: seen.json[k] for k in ("status", "keypoints", "visibility",
                                                            "color")},
                 **{"If-Match": seen.headers["ETag"]})
    assert r.status_code == 403 and "only reviewers may edit" in r.json["message"]
    # ...and lara's own save of her crop clears the edit fields.
    mine = lara.get(image(crop))
    r = lara.put(image(crop), body, **{"If-Match": mine.headers["ETag"]})
    assert r.status_code == 200 and r.json["annotation"]["edited_by"] is None


def test_old_files_load_and_keep_their_bytes(local_store: LocalStore) -> None:
    crop = good_store(local_store, 1)[0]
    data = local_store.get(annotation_key(crop.name))[0]
    ann = parse_annotation(data)
    assert ann.review is None and ann.edited_by is None and ann.edit_px is None
    assert ann.to_json() == data and b"review" not in data
    legacy = parse_annotation({"keypoints": annotation(crop)["keypoints"]})
    assert legacy.review is None and b"review" not in legacy.to_json()


def test_the_agreement_figures_never_keep_a_request_waiting_once_known(monkeypatch) -> None:
    """AgreementCache is two Refreshed values: stale figures are answered at once while one
    background thread works out the new ones (it used to compute them under a lock, in the
    request, with every other request waiting)."""
    from app import stats
    from conedata import agreement

    gate, calls = threading.Event(), []

    def slow(kind: str) -> Any:
        def compute(store: Any) -> dict[str, Any]:
            calls.append(kind)
            if len(calls) > 2:
                assert gate.wait(10)
            return {"n": len(calls)}
        return compute

    monkeypatch.setattr(agreement, "report", slow("report"))
    monkeypatch.setattr(agreement, "disagreements", slow("apart"))
    monkeypatch.setattr(stats, "AGREEMENT_SECONDS", 0.0)
    cache = stats.AgreementCache(LocalStore(Path("/nonexistent")))
    first = cache.get(), cache.disagreements()
    assert first == ({"n": 1}, {"n": 2})
    started = time.monotonic()
    for _ in range(5):  # stale at once: each is answered from the last value
        assert (cache.get(), cache.disagreements()) == first
    assert time.monotonic() - started < 1.0
    gate.set()
    deadline = time.monotonic() + 10
    while cache.get() == first[0] or cache.disagreements() == first[1]:
        assert time.monotonic() < deadline, "the figures were never refreshed"
        time.sleep(0.01)


@pytest.mark.parametrize("review_store", ["local_store"], indirect=True)  # a list and gets only
def test_a_returned_then_fixed_crop_is_listed_as_such_with_its_return(app, labelled) -> None:
    """The fix clears the review; the list still says who returned it, the note and the points
    then, and the review filters tell returned now, fixed since, and ever returned apart."""
    rita, lara = User(app, "rita"), User(app, "lara")
    fixed_crop, still, other = labelled[0], labelled[1], labelled[2]
    for crop, note in ((fixed_crop, "base_right is off the cone"), (still, "swap L/R")):
        r = rita.review(image(crop), {"state": "returned", "note": note},
                        rita.get(image(crop)).headers["ETag"])
        assert r.status_code == 200, r.json
    before = rita.get(image(fixed_crop)).json
    got = lara.next()
    while got.json["image"] != image(fixed_crop):  # her two returned crops come first
        lara.c.delete(f"/api/claims/{got.json['image']}", headers=lara.h())
        got = lara.next([image(still)])
    body = {k: before[k] for k in ("status", "keypoints", "visibility", "color")}
    body["keypoints"] = [*before["keypoints"][:5], [before["keypoints"][5][0] - 2.0,
                                                    before["keypoints"][5][1]]]
    assert lara.put(image(fixed_crop), body,
                    **{"If-Match": f'"{got.json["etag"]}"'}).status_code == 200

    def listed(q: str) -> dict[str, Any]:
        r = rita.c.get(f"/api/annotations?review={q}")
        assert r.status_code == 200, r.json
        return {i["name"]: i for i in r.json["items"]}

    assert set(listed("returned")) == {still.name}  # returned now, waiting for the fix
    assert set(listed("fixed")) == {fixed_crop.name}
    assert set(listed("was_returned")) == {fixed_crop.name, still.name}
    item = listed("none")[fixed_crop.name]  # not reviewed since the fix: in the queue too
    assert item["annotation"]["review"] is None and item["annotation"]["revision"] == 3
    ret = item["last_return"]
    assert ret["by"] == "rita" and ret["note"] == "base_right is off the cone"
    assert ret["revision"] == 2 and ret["labeler"] == "lara"
    assert ret["keypoints"] == before["keypoints"] != item["annotation"]["keypoints"]
    assert listed("none")[other.name]["last_return"] is None
    # ...and a process that did not see the fix finds it in history/ (a new app, same store).
    again = User(team_app(app.config["STORE"], Path(app.config["USERS_FILE"]).parent), "rita")
    items = again.c.get("/api/annotations?review=fixed").json["items"]
    assert [i["name"] for i in items] == [fixed_crop.name]
    assert items[0]["last_return"]["note"] == "base_right is off the cone"
    r = rita.review(image(fixed_crop), {"state": "accepted"},
                    rita.get(image(fixed_crop)).headers["ETag"])
    assert r.status_code == 200
    assert set(listed("fixed")) == set() and fixed_crop.name in listed("was_returned")
