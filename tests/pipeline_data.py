"""Small stores for the pipeline tests: good synthetic crops, and a store full of broken things."""

from __future__ import annotations

import json
from typing import Any

import cv2
import numpy as np

from conedata import synth
from conedata.layout import annotation_key, image_key
from conedata.schema import Annotation
from conedata.storage import Store


def annotation(crop: synth.SynthCrop, **changes: Any) -> dict[str, Any]:
    ann = {
        "schema_version": 1,
        "image": image_key(crop.name),
        "width": crop.width,
        "height": crop.height,
        "status": "labeled",
        "keypoints": [[round(x, 3), round(y, 3)] for x, y in crop.keypoints],
        "visibility": list(crop.visibility),
        "color": crop.color,
        "labeler": "tester",
        "source": crop.source,
        "revision": 1,
    }
    ann.update(changes)
    return ann


def answer(crop: synth.SynthCrop) -> dict[str, Any]:
    """What a labeler's save sends for `crop`: its true points, no server fields."""
    body = annotation(crop)
    return {k: body[k] for k in ("status", "keypoints", "visibility", "color")}


def put_crop(store: Store, crop: synth.SynthCrop, **changes: Any) -> None:
    store.put(image_key(crop.name), crop.data)
    data = Annotation.model_validate(annotation(crop, **changes)).to_json()
    store.put(annotation_key(crop.name), data)


def good_store(store: Store, count: int = 24, seed: int = 0) -> list[synth.SynthCrop]:
    """`count` labelled synthetic crops with exact keypoints."""
    crops = list(synth.generate(count, seed))
    for crop in crops:
        put_crop(store, crop)
    return crops


def _raw(store: Store, name: str, image: bytes | None, ann: dict[str, Any] | bytes | None) -> None:
    if image is not None:
        store.put(image_key(name), image)
    if ann is not None:
        data = ann if isinstance(ann, bytes) else json.dumps(ann).encode()
        store.put(annotation_key(name), data)


def broken_store(store: Store, good: int = 16) -> tuple[list[synth.SynthCrop], dict[str, str]]:
    """Good crops plus one of every broken thing; returns (good crops, {key: reason})."""
    crops = good_store(store, good)
    # A name that needs quoting in CSV, JSON and URLs alike.
    odd = next(iter(synth.generate(1, seed=98)))
    odd = synth.SynthCrop(**{**odd.__dict__, "name": 'odd name, "q" ü+1.jpg'})
    put_crop(store, odd)
    crops.append(odd)
    spare = list(synth.generate(12, seed=99))
    c = spare[0]
    expected: dict[str, str] = {}

    def bad(name: str, reason: str, image: bytes | None, ann: Any, key: str = "ann") -> None:
        _raw(store, name, image, ann)
        expected[annotation_key(name) if key == "ann" else image_key(name)] = reason

    bad("bad_truncated.jpg", "undecodable_image", c.data[: len(c.data) // 2],
        annotation(c, image="cone_img/bad_truncated.jpg"), key="img")
    bad("bad_text.jpg", "undecodable_image", b"this is not a JPEG, just text\n",
        annotation(c), key="img")
    bad("bad_json.jpg", "invalid_json", spare[1].data, b'{"keypoints": [[1, 2], oops')
    seven = annotation(spare[2])
    seven["keypoints"] = seven["keypoints"] + [[1.0, 1.0]]
    bad("bad_seven.jpg", "keypoint_count", spare[2].data, seven)
    nan = annotation(spare[3])
    nan["keypoints"][2] = [float("nan"), 3.0]
    bad("bad_nan.jpg", "keypoint_not_finite", spare[3].data, nan)
    huge = np.zeros((20, 5000, 3), np.uint8)
    bad("bad_huge.png", "image_too_large", cv2.imencode(".png", huge)[1].tobytes(),
        annotation(spare[4], width=5000, height=20, keypoints=[[k * 10.0, 10.0] for k in range(6)]),
        key="img")
    bad("bad_missing.jpg", "missing_image", None, annotation(spare[5]))
    bad("bad_visibility.jpg", "bad_visibility", spare[6].data, annotation(spare[6], visibility=[2, 2, 3, 2, 2, 2]))
    outside = annotation(spare[7])
    outside["keypoints"][0] = [-5.0, 3.0]
    bad("bad_outside.jpg", "keypoint_outside_image", spare[7].data, outside)
    bad("bad_size.jpg", "size_mismatch", spare[8].data,
        annotation(spare[8], width=spare[8].width + 7))
    tiny = cv2.imencode(".jpg", np.full((8, 8, 3), 128, np.uint8))[1].tobytes()
    pts = [[1, 7], [2, 5], [3, 2], [5, 2], [6, 5], [7, 7]]
    bad("bad_tiny.jpg", "too_small", tiny,
        annotation(spare[9], width=8, height=8, keypoints=pts), key="img")
    bad("zz_dup.jpg", "duplicate_image", crops[0].data, annotation(crops[0]), key="img")
    _raw(store, "rejected_one.jpg", spare[10].data,
         {"schema_version": 1, "status": "rejected", "reject_reason": "blurry"})
    expected[annotation_key("rejected_one.jpg")] = "rejected:blurry"
    _raw(store, "unlabelled_one.jpg", spare[11].data, None)
    expected[image_key("unlabelled_one.jpg")] = "unlabelled"
    return crops, expected
