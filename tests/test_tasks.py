"""The crops handed out before the plain queue (app/tasks.py): a crop both gold and in the
overlap set, returned crops after their grace period, and skips across two processes."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

from api_users import User, team_app
from pipeline_data import annotation, put_crop

from conedata import synth
from conedata.layout import annotation_key, gold_answer_key, gold_key, image_key, second_key
from conedata.schema import parse_annotation
from conedata.storage import LocalStore


def answer(crop: synth.SynthCrop) -> dict[str, Any]:
    body = annotation(crop)
    return {k: body[k] for k in ("status", "keypoints", "visibility", "color")}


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
