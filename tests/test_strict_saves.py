"""A save through the app's API is held to the schema's strict rules (issue 24, item 17): an
integer visibility, no coordinate past any crop, a point not in the crop stored on its border."""

from __future__ import annotations

import json
from typing import Any

import pytest

from app import create_app
from conedata import synth
from conedata.layout import annotation_key, image_key
from conedata.storage import LocalStore

SECRET = "test-secret-key-0123456789abcdef"


@pytest.fixture
def labeler(local_store: LocalStore) -> tuple[Any, str, synth.SynthCrop]:
    crop = next(iter(synth.generate(1, seed=11)))
    local_store.put(image_key(crop.name), crop.data)
    app = create_app({"TESTING": True, "STORE": local_store, "NO_AUTH": True,
                      "SECRET_KEY": SECRET})
    client = app.test_client()
    token = client.get("/api/session").json["csrf_token"]
    r = client.post("/api/session", json={"labeler": "ann"}, headers={"X-CSRF-Token": token})
    token = r.json["csrf_token"]
    image = client.post("/api/next", headers={"X-CSRF-Token": token}).json["image"]
    assert image == image_key(crop.name)
    return (client, token), image, crop


def _put(labeler: Any, image: str, body: dict[str, Any]) -> Any:
    client, token = labeler
    return client.put(f"/api/annotations/{image}", data=json.dumps(body),
                      content_type="application/json",
                      headers={"X-CSRF-Token": token, "If-None-Match": "*"})


def _body(crop: synth.SynthCrop) -> dict[str, Any]:
    return {"status": "labeled", "color": crop.color,
            "keypoints": [[min(max(x, 0), crop.width), min(max(y, 0), crop.height)]
                          for x, y in crop.keypoints], "visibility": [2] * 6}


@pytest.mark.parametrize("change", ["float_visibility", "huge_hidden_point"])
def test_a_save_the_schema_refuses_writes_nothing(labeler: Any, local_store: LocalStore,
                                                  change: str) -> None:
    client, image, crop = labeler
    body = _body(crop)
    if change == "float_visibility":
        body["visibility"][3] = 2.0
        want = "visibility[3]"
    else:
        body["keypoints"][0], body["visibility"][0] = [1e308, -1e308], 0
        want = "keypoints[0]"
    r = _put(client, image, body)
    assert r.status_code == 400, r.json
    assert want in r.json["message"] + " ".join(r.json.get("details") or [])
    assert local_store.etag(annotation_key(image)) is None


def test_a_hidden_point_is_stored_on_the_border(labeler: Any, local_store: LocalStore) -> None:
    client, image, crop = labeler
    body = _body(crop)
    body["keypoints"][5], body["visibility"][5] = [crop.width + 40.0, -12.5], 0
    r = _put(client, image, body)
    assert r.status_code in (200, 201), r.json
    stored = json.loads(local_store.get(annotation_key(image))[0])
    assert stored["keypoints"][5] == [float(crop.width), 0.0]
    assert stored["visibility"][5] == 0 and type(stored["visibility"][0]) is int
