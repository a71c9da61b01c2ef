"""The JSON API through Flask's test client, over a local store and over moto."""

from __future__ import annotations

import json
import socket
from typing import Any

import pytest
from jinja2 import StrictUndefined

from app import create_app
from app.stats import read_batch
from conedata import synth
from conedata.layout import annotation_key, image_key
from conedata.schema import TEMPLATE, parse_annotation
from conedata.storage import S3Store, Store, md5_etag, s3_client

SECRET = "test-secret-key-0123456789abcdef"


@pytest.fixture(params=["local_store", "moto_store"])
def api_store(request: pytest.FixtureRequest) -> Store:
    return request.getfixturevalue(request.param)


@pytest.fixture
def crops(api_store: Store) -> list[synth.SynthCrop]:
    out = list(synth.generate(5, seed=7))
    for c in out:
        api_store.put(image_key(c.name), c.data)
    return out


def make_app(store: Any, **extra: Any) -> Any:
    app = create_app({"TESTING": True, "STORE": store, "NO_AUTH": True, "SECRET_KEY": SECRET,
                      **extra})
    app.jinja_env.undefined = StrictUndefined
    return app


@pytest.fixture
def app(api_store: Store, crops: list[synth.SynthCrop]) -> Any:
    return make_app(api_store)


class Labeler:
    """A test client logged in under a name, sending the CSRF token."""

    def __init__(self, app: Any, name: str | None) -> None:
        self.c = app.test_client()
        self.token = self.c.get("/api/session").json["csrf_token"]
        if name:
            r = self.c.post("/api/session", json={"labeler": name}, headers=self.h())
            assert r.status_code == 200, r.json
            self.token = r.json["csrf_token"]

    def h(self, **more: str) -> dict[str, str]:
        return {"X-CSRF-Token": self.token, **more}

    def next(self) -> Any:
        return self.c.post("/api/next", headers=self.h())

    def put(self, image: str, body: Any, **headers: str) -> Any:
        data = body if isinstance(body, bytes | str) else json.dumps(body)
        return self.c.put(f"/api/annotations/{image}", data=data,
                          content_type="application/json", headers=self.h(**headers))


def good_body(crop: synth.SynthCrop) -> dict[str, Any]:
    return {"status": "labeled", "keypoints": [list(p) for p in crop.keypoints],
            "visibility": list(crop.visibility), "color": crop.color}


def by_image(crops: list[synth.SynthCrop], image: str) -> synth.SynthCrop:
    return next(c for c in crops if image_key(c.name) == image)


# --- session, template, pages -----------------------------------------------------------------


def test_session_and_csrf(app: Any) -> None:
    c = app.test_client()
    s = c.get("/api/session").json
    assert s["labeler"] is None and s["csrf_token"] and s["auth"] is False
    r = c.post("/api/session", json={"labeler": "ann"})
    assert r.status_code == 403 and r.json["error"] == "Forbidden"
    r = c.post("/api/session", json={"labeler": "ann"}, headers={"X-CSRF-Token": "wrong"})
    assert r.status_code == 403
    r = c.post("/api/session", json={"labeler": "<b>x</b>"}, headers={"X-CSRF-Token": s["csrf_token"]})
    assert r.status_code == 400
    r = c.post("/api/session", json={"labeler": "ann"}, headers={"X-CSRF-Token": s["csrf_token"]})
    assert r.status_code == 200 and r.json["labeler"] == "ann"
    assert c.get("/api/session").json["labeler"] == "ann"


def test_session_cookie_flags(app: Any) -> None:
    r = app.test_client().get("/api/session")
    cookie = r.headers["Set-Cookie"]
    assert "HttpOnly" in cookie and "SameSite=Lax" in cookie


def test_template(app: Any) -> None:
    t = app.test_client().get("/api/template").json
    assert t["keypoints"] == list(TEMPLATE.keypoints)
    assert t["flip_idx"] == [5, 4, 3, 2, 1, 0]
    assert t["swap_code"] == "left_right_swap"


def test_pages_render(app: Any) -> None:
    c = Labeler(app, "ann").c
    for path in ("/label", "/review", "/progress"):
        r = c.get(path)
        assert r.status_code == 200, path
        assert b"conedata" in r.data and b"csrf-token" in r.data
    assert c.get("/").status_code == 302


def test_api_needs_a_name(app: Any) -> None:
    anon = Labeler(app, None)
    r = anon.next()
    assert r.status_code == 401 and r.json["error"] == "Unauthorized"
    assert anon.c.get("/api/progress").status_code == 401


# --- claims -----------------------------------------------------------------------------------


def test_next_claims_distinct_crops_then_204(app: Any, api_store: Store,
                                             crops: list[synth.SynthCrop]) -> None:
    a, b = Labeler(app, "ann"), Labeler(app, "bob")
    got = []
    for who in (a, b, a, b, a):
        r = who.c.post("/api/next", json={"exclude": [g["image"] for g in got]}, headers=who.h())
        assert r.status_code == 200, r.json
        got.append(r.json)
    assert len({g["image"] for g in got}) == 5
    crop = by_image(crops, got[0]["image"])
    assert (got[0]["width"], got[0]["height"]) == (crop.width, crop.height)
    assert got[0]["url"] == f"/api/images/{got[0]['image']}"
    assert got[0]["claim_expires_at"].endswith("Z")
    claim = json.loads(api_store.get(f"claims/{crop.name}.json")[0])
    assert claim["labeler"] == "ann"
    # Everything is claimed now: bob gets nothing that ann holds.
    assert b.c.post("/api/next", json={"exclude": [g["image"] for g in got]},
                    headers=b.h()).status_code == 204


def test_next_resumes_own_claim(app: Any) -> None:
    a = Labeler(app, "ann")
    first = a.next().json["image"]
    assert a.next().json["image"] == first  # a reloaded page resumes
    r = a.c.post("/api/next", json={"exclude": [first]}, headers=a.h())
    assert r.json["image"] != first


def test_next_skips_annotated_crops(api_store: Store, crops: list[synth.SynthCrop]) -> None:
    for c in crops[:4]:
        ann = parse_annotation({**good_body(c), "schema_version": 1, "image": image_key(c.name)})
        api_store.put(annotation_key(c.name), ann.to_json())
    a = Labeler(make_app(api_store), "ann")
    assert a.next().json["image"] == image_key(crops[4].name)
    assert a.c.post("/api/next", json={"exclude": [image_key(crops[4].name)]},
                    headers=a.h()).status_code == 204


def test_next_takes_over_expired_claims(api_store: Store, crops: list[synth.SynthCrop]) -> None:
    app = make_app(api_store, CLAIM_TTL=-1)  # every claim is born expired
    a, b = Labeler(app, "ann"), Labeler(app, "bob")
    taken = a.next().json["image"]
    ex: list[str] = []
    seen = set()
    for _ in range(len(crops)):
        r = b.c.post("/api/next", json={"exclude": ex}, headers=b.h())
        ex.append(r.json["image"])
        seen.add(r.json["image"])
    assert taken in seen


def test_next_bad_body(app: Any) -> None:
    a = Labeler(app, "ann")
    assert a.c.post("/api/next", data="{", content_type="application/json",
                    headers=a.h()).status_code == 400
    r = a.c.post("/api/next", json={"exclude": "x"}, headers=a.h())
    assert r.status_code == 400 and r.json["message"]


def test_release_claim(app: Any, api_store: Store) -> None:
    a, b = Labeler(app, "ann"), Labeler(app, "bob")
    image = a.next().json["image"]
    r = b.c.delete(f"/api/claims/{image}", headers=b.h())
    assert r.status_code == 409 and r.json["claimed_by"] == "ann"
    assert a.c.delete(f"/api/claims/{image}").status_code == 403  # no CSRF token
    assert a.c.delete(f"/api/claims/{image}", headers=a.h()).status_code == 204
    assert api_store.etag(f"claims/{image.split('/')[-1]}.json") is None
    assert a.c.delete(f"/api/claims/{image}", headers=a.h()).status_code == 404


def test_renew_claim(app: Any) -> None:
    a, b = Labeler(app, "ann"), Labeler(app, "bob")
    got = a.next().json
    r = a.c.put(f"/api/claims/{got['image']}", headers=a.h())
    assert r.status_code == 200 and r.json["claim_expires_at"] >= got["claim_expires_at"]
    assert b.c.put(f"/api/claims/{got['image']}", headers=b.h()).status_code == 409
    assert a.c.put("/api/claims/cone_img/nope.png", headers=a.h()).status_code == 404


# --- images -----------------------------------------------------------------------------------


def test_image_bytes_and_caching(app: Any, crops: list[synth.SynthCrop]) -> None:
    a = Labeler(app, "ann")
    crop = crops[0]
    r = a.c.get(f"/api/images/{image_key(crop.name)}")
    assert r.status_code == 200 and r.data == crop.data  # never re-encoded
    assert r.mimetype == ("image/png" if crop.name.endswith(".png") else "image/jpeg")
    assert r.headers["ETag"] == f'"{md5_etag(crop.data)}"'
    assert "immutable" in r.headers["Cache-Control"]
    r2 = a.c.get(f"/api/images/{image_key(crop.name)}",
                 headers={"If-None-Match": r.headers["ETag"]})
    assert r2.status_code == 304
    assert a.c.get(f"/api/images/{crop.name}").data == crop.data  # bare names work too


@pytest.mark.parametrize("path, status", [
    ("cone_img/missing.png", 404),
    ("cone_img/../annotations/x.json", 400),
    ("cone_img/%2e%2e/claims/x.json", 400),
    ("annotations/x.json", 400),
    ("cone_img/sub/x.png", 400),
    ("cone_img/notes.txt", 404),
], ids=["unknown", "dotdot", "encoded-dotdot", "other-prefix", "subfolder", "not-an-image"])
def test_image_errors(app: Any, path: str, status: int) -> None:
    r = Labeler(app, "ann").c.get(f"/api/images/{path}")
    assert r.status_code == status
    assert r.json["error"] and r.json["message"]


# --- saving -----------------------------------------------------------------------------------


def test_first_save_then_update(app: Any, api_store: Store, crops: list[synth.SynthCrop]) -> None:
    a = Labeler(app, "ann")
    image = a.next().json["image"]
    crop = by_image(crops, image)
    body = {**good_body(crop), "labeler": "mallory", "revision": 99, "width": 1}
    r = a.put(image, body, **{"If-None-Match": "*"})
    assert r.status_code == 201, r.json
    etag = r.headers["ETag"]
    assert etag.startswith('"') and etag.strip('"') == r.json["etag"]
    stored, store_etag = api_store.get(annotation_key(crop.name))
    assert store_etag == etag.strip('"')
    ann = parse_annotation(stored)
    assert ann.labeler == "ann" and ann.revision == 1 and ann.updated_at is not None
    assert (ann.width, ann.height) == (crop.width, crop.height)
    assert ann.image == image
    assert [list(p) for p in ann.keypoints] == [list(p) for p in crop.keypoints]  # floats kept
    assert r.json["warnings"] == [] and r.json["score"] == 1.0
    # The claim is released after the save, and the crop is never handed out again.
    assert api_store.etag(f"claims/{crop.name}.json") is None
    app.extensions["stats"].flush()
    assert [name for k in api_store.list("stats/") for name, _, _ in read_batch(api_store, k)] \
        == [crop.name]

    g = a.c.get(f"/api/annotations/{image}")
    assert g.status_code == 200 and g.headers["ETag"] == etag and g.json["revision"] == 1

    body2 = {**good_body(crop), "color": "unknown_cone"}
    r2 = a.put(image, body2, **{"If-Match": etag})
    assert r2.status_code == 200 and r2.json["annotation"]["revision"] == 2
    # The old ETag is stale now: 412 with what is stored, so the page can show it.
    r3 = a.put(image, good_body(crop), **{"If-Match": etag})
    assert r3.status_code == 412
    assert r3.json["current"]["color"] == "unknown_cone"
    assert r3.json["etag"] == r2.json["etag"]
    assert r3.headers["ETag"] == f'"{r2.json["etag"]}"'
    r4 = a.put(image, good_body(crop), **{"If-None-Match": "*"})
    assert r4.status_code == 412 and r4.json["current"]["revision"] == 2


def test_reject(app: Any, api_store: Store) -> None:
    a = Labeler(app, "ann")
    image = a.next().json["image"]
    r = a.put(image, {"status": "rejected", "reject_reason": "blurry"},
              **{"If-None-Match": "*"}, **{"X-Labeling-Seconds": "3.5"})
    assert r.status_code == 201, r.json
    ann = parse_annotation(api_store.get(annotation_key(image))[0])
    assert ann.status == "rejected" and ann.reject_reason == "blurry" and ann.keypoints is None
    app.extensions["stats"].flush()
    app.extensions["stats"].flush()  # nothing new: no second object
    (key,) = api_store.list("stats/")
    assert list(read_batch(api_store, key)) == [(image.split("/")[-1], "ann", 3.5)]


def _seven(crop: synth.SynthCrop) -> dict[str, Any]:
    b = good_body(crop)
    b["keypoints"].append([1.0, 1.0])
    return b


def _outside(crop: synth.SynthCrop) -> dict[str, Any]:
    b = good_body(crop)
    b["keypoints"][2] = [crop.width + 5.0, 1.0]
    b["visibility"][2] = 2
    return b


@pytest.mark.parametrize("make, needle", [
    (lambda c: b"{not json", "not valid JSON"),
    (lambda c: b"[1, 2]", "JSON object"),
    (lambda c: json.dumps(good_body(c)).replace("[", "[NaN, ", 2).replace("[NaN, ", "[", 1),
     "not"),
    (_seven, "exactly 6 points"),
    (_outside, "outside the image"),
    (lambda c: {**good_body(c), "visibility": [3] * 6}, "visibility"),
    (lambda c: {"status": "rejected"}, "reject_reason"),
    (lambda c: {"status": "rejected", "reject_reason": "bored"}, "reject_reason"),
    (lambda c: {**good_body(c), "color": "green_cone"}, "color"),
    (lambda c: {**good_body(c), "extra": 1}, "extra"),
    (lambda c: {**good_body(c), "schema_version": 2}, "schema_version"),
], ids=["bad-json", "not-object", "nan", "seven-points", "outside", "visibility", "no-reason",
        "bad-reason", "bad-color", "extra-field", "schema-version"])
def test_invalid_bodies(app: Any, api_store: Store, crops: list[synth.SynthCrop], make: Any,
                        needle: str) -> None:
    a = Labeler(app, "ann")
    image = a.next().json["image"]
    r = a.put(image, make(by_image(crops, image)), **{"If-None-Match": "*"})
    assert r.status_code == 400, r.json
    text = r.json["message"] + " " + " ".join(r.json["details"] or [])
    assert needle in text, text
    assert api_store.etag(annotation_key(image)) is None  # nothing written


def test_nan_names_the_point(app: Any, crops: list[synth.SynthCrop]) -> None:
    a = Labeler(app, "ann")
    image = a.next().json["image"]
    body = json.dumps(good_body(by_image(crops, image)))
    body = body.replace('"keypoints": [[', '"keypoints": [[NaN, 0], [', 1)
    body = body.replace("]], \"visibility\"", "]], \"visibility\"")
    doc = json.loads(body)
    doc["keypoints"] = doc["keypoints"][:6]
    r = a.put(image, json.dumps(doc).replace("NaN", "NaN"), **{"If-None-Match": "*"})
    assert r.status_code == 400
    assert any("keypoints[0]" in m and "finite" in m for m in r.json["details"]), r.json


def test_save_errors(app: Any, crops: list[synth.SynthCrop]) -> None:
    a, b = Labeler(app, "ann"), Labeler(app, "bob")
    image = a.next().json["image"]
    body = good_body(by_image(crops, image))
    # No precondition at all.
    r = a.put(image, body)
    assert r.status_code == 428
    # No CSRF token.
    r = a.c.put(f"/api/annotations/{image}", json=body, headers={"If-None-Match": "*"})
    assert r.status_code == 403
    # Someone else's live claim.
    r = b.put(image, body, **{"If-None-Match": "*"})
    assert r.status_code == 409 and r.json["claimed_by"] == "ann"
    # Unknown crop and bad keys.
    assert a.put("cone_img/nope.png", body, **{"If-None-Match": "*"}).status_code == 404
    assert a.put("cone_img/../x.png", body, **{"If-None-Match": "*"}).status_code == 400
    assert a.put("cone_img/%2e%2e/x.png", body, **{"If-None-Match": "*"}).status_code == 400
    # Oversized body: 413 as JSON.
    r = a.put(image, b'{"pad": "' + b"x" * 100_000 + b'"}', **{"If-None-Match": "*"})
    assert r.status_code == 413 and r.json["error"] == "Request Entity Too Large"
    # And the owner still saves fine.
    assert a.put(image, body, **{"If-None-Match": "*"}).status_code == 201


def test_get_annotation_errors(app: Any) -> None:
    a = Labeler(app, "ann")
    assert a.c.get("/api/annotations/cone_img/nope.png").status_code == 404
    assert a.c.get("/api/annotations/cone_img/../x").status_code == 400


def test_invalid_stored_file_is_shown_raw(app: Any, api_store: Store,
                                          crops: list[synth.SynthCrop]) -> None:
    api_store.put(annotation_key(crops[0].name), b'{"status": "labeled", "keypoints": [[1, 2]]}')
    r = Labeler(app, "ann").c.get(f"/api/annotations/{image_key(crops[0].name)}")
    assert r.status_code == 200 and r.json["invalid"] and r.json["raw"]["keypoints"] == [[1, 2]]


# --- review, progress, geometry --------------------------------------------------------------


def test_list_and_progress(app: Any, crops: list[synth.SynthCrop]) -> None:
    a, b = Labeler(app, "ann"), Labeler(app, "bob")
    ia = a.next().json["image"]
    ib = b.next().json["image"]
    assert a.put(ia, good_body(by_image(crops, ia)), **{"If-None-Match": "*"},
                 **{"X-Labeling-Seconds": "4"}).status_code == 201
    assert b.put(ib, {"status": "rejected", "reject_reason": "blurry", "color": "blue_cone"},
                 **{"If-None-Match": "*"}).status_code == 201
    ic = a.c.post("/api/next", json={"exclude": [ia]}, headers=a.h()).json["image"]
    sw = good_body(by_image(crops, ic))
    sw["keypoints"] = sw["keypoints"][::-1]
    r = a.put(ic, sw, **{"If-None-Match": "*"}, **{"X-Labeling-Seconds": "6"})
    assert r.status_code == 201 and any(w["code"] == "left_right_swap" for w in r.json["warnings"])

    lst = a.c.get("/api/annotations").json
    assert lst["matched"] == 3 and lst["labelers"] == ["ann", "bob"]
    assert {i["image"] for i in a.c.get("/api/annotations?labeler=ann").json["items"]} == {ia, ic}
    assert [i["image"] for i in a.c.get("/api/annotations?status=rejected").json["items"]] == [ib]
    assert [i["image"] for i in a.c.get("/api/annotations?warnings=1").json["items"]] == [ic]
    assert a.c.get("/api/annotations?warnings=0").json["matched"] == 2
    colors = [by_image(crops, ia).color, "blue_cone", by_image(crops, ic).color]
    assert a.c.get("/api/annotations?color=blue_cone").json["matched"] == colors.count("blue_cone")
    page = a.c.get("/api/annotations?limit=1").json
    assert len(page["items"]) == 1 and page["next"] == page["items"][0]["name"]
    page2 = a.c.get(f"/api/annotations?limit=5&after={page['next']}").json
    assert len(page2["items"]) == 2
    assert a.c.get("/api/annotations?status=bogus").status_code == 400
    assert a.c.get("/api/annotations?warnings=maybe").status_code == 400
    assert a.c.get("/api/annotations?limit=x").status_code == 400

    p = a.c.get("/api/progress").json
    assert (p["total"], p["labeled"], p["rejected"], p["remaining"]) == (5, 2, 1, 2)
    ann = next(x for x in p["labelers"] if x["labeler"] == "ann")
    assert ann["labeled"] == 2 and ann["median_seconds"] == 5.0 and ann["reject_rate"] == 0.0
    bob = next(x for x in p["labelers"] if x["labeler"] == "bob")
    assert bob["rejected"] == 1 and bob["reject_rate"] == 1.0
    assert p["with_warnings"] == 1


def test_geometry(app: Any, crops: list[synth.SynthCrop]) -> None:
    a = Labeler(app, "ann")
    c = crops[0]
    body = {**good_body(c), "width": c.width, "height": c.height}
    r = a.c.post("/api/geometry", json=body, headers=a.h())
    assert r.status_code == 200 and r.json["ok"] and not r.json["swap"]
    body["keypoints"] = body["keypoints"][::-1]
    r = a.c.post("/api/geometry", json=body, headers=a.h())
    assert r.json["swap"] and r.json["warnings"][0]["points"]
    assert a.c.post("/api/geometry", json=body).status_code == 403
    r = a.c.post("/api/geometry", json={"keypoints": [[0, 0]] * 7, "visibility": [2] * 7},
                 headers=a.h())
    assert r.status_code == 400 and "exactly 6" in r.json["details"][0]
    r = a.c.post("/api/geometry", json={**body, "width": -1}, headers=a.h())
    assert r.status_code == 400


# --- store trouble -----------------------------------------------------------------------------


def _dead_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_store_down_gives_503() -> None:
    store = S3Store(s3_client(f"http://127.0.0.1:{_dead_port()}"), "cones")
    app = make_app(store)
    a = Labeler(app, "ann")
    for r in (a.next(), a.c.get("/api/images/cone_img/a.png"),
              a.c.get("/api/annotations/cone_img/a.png"),
              a.put("cone_img/a.png", {"status": "rejected", "reject_reason": "blurry"},
                    **{"If-None-Match": "*"}),
              a.c.get("/api/progress")):
        assert r.status_code == 503, (r.status_code, r.data[:300])
        assert r.json["error"] == "Service Unavailable"
        assert "unavailable" in r.json["message"] and "Traceback" not in r.get_data(as_text=True)
        assert r.headers["Retry-After"] == "5"


def test_crop_metadata_prefills_colour_and_source(api_store: Store,
                                                  crops: list[synth.SynthCrop]) -> None:
    # `conedata crop` leaves crops/<name>.json with the frame and the colour beside each crop.
    for c in crops:
        api_store.put(f"crops/{c.name}.json",
                      json.dumps({"source": f"frame_{c.name}", "color": "large_orange_cone"}).encode())
    a = Labeler(make_app(api_store), "ann")
    got = a.next().json
    assert got["color"] == "large_orange_cone"
    crop = by_image(crops, got["image"])
    r = a.put(got["image"], good_body(crop), **{"If-None-Match": "*"})
    assert r.status_code == 201 and r.json["annotation"]["source"] == f"frame_{crop.name}"
    body = {**good_body(crop), "source": "mine"}
    r = a.put(got["image"], body, **{"If-Match": r.headers["ETag"]})
    assert r.json["annotation"]["source"] == "mine"  # what the labeler sends wins
