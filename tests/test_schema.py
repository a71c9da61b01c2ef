"""The annotation schema: strict on what matters, tolerant of the authors' older files."""

from __future__ import annotations

import json
import math

import pytest

from conedata.schema import (
    FLIP_IDX,
    KEYPOINT_NAMES,
    SKELETON,
    TEMPLATE,
    Annotation,
    SchemaError,
    json_schema,
    parse_annotation,
)

POINTS = [[9.5, 55.0], [12.2, 40.1], [15.0, 22.8], [32.6, 22.5], [35.1, 39.7], [38.4, 54.6]]


def good(**changes: object) -> dict:
    doc = {
        "schema_version": 1,
        "image": "cone_img/amz_00412_3.jpg",
        "width": 48,
        "height": 64,
        "status": "labeled",
        "keypoints": [list(p) for p in POINTS],
        "visibility": [2, 2, 2, 2, 2, 2],
        "color": "yellow_cone",
        "reject_reason": None,
        "labeler": "masha",
        "source": "amz_00412",
        "updated_at": "2026-12-12T10:00:00Z",
        "revision": 3,
    }
    doc.update(changes)
    return doc


def test_design_example_round_trips() -> None:
    ann = parse_annotation(json.dumps(good()))
    assert ann.keypoints == [tuple(p) for p in POINTS]
    again = parse_annotation(ann.to_json())
    assert again == ann
    assert ann.name == "amz_00412_3.jpg"


def test_floats_stay_floats() -> None:
    pts = [[x + 0.123456789, y + 0.25] for x, y in POINTS]
    ann = parse_annotation(good(keypoints=pts))
    assert json.loads(ann.to_json())["keypoints"] == pts


def _seven() -> list:
    return [*POINTS, [1.0, 1.0]]


def _with(i: int, point: object) -> list:
    pts = [list(p) for p in POINTS]
    pts[i] = point
    return pts


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"keypoints": _seven()}, "exactly 6 points, got 7"),
        ({"keypoints": POINTS[:5]}, "exactly 6 points, got 5"),
        ({"keypoints": _with(3, [51.2, 30.0])},
         r"keypoints\[3\] \(stripe_top_right\): x=51.2 is outside the image width 48"),
        ({"keypoints": _with(0, [10.0, 64.6])},
         r"keypoints\[0\] \(base_left\): y=64.6 is outside the image height 64"),
        ({"keypoints": _with(1, [-0.6, 30.0])}, r"keypoints\[1\] \(stripe_bottom_left\): x=-0.6"),
        ({"keypoints": _with(2, [float("nan"), 3.0])}, r"keypoints\[2\] \(stripe_top_left\): x=nan"),
        ({"keypoints": _with(4, [3.0, float("inf")])}, r"keypoints\[4\].*y=inf is not finite"),
        ({"keypoints": _with(5, ["3", 4.0])}, r"keypoints\[5\] \(base_right\): x='3' is not a number"),
        ({"keypoints": _with(5, [True, 4.0])}, r"keypoints\[5\].*not a number"),
        ({"keypoints": _with(0, [1.0, 2.0, 3.0])}, r"keypoints\[0\] \(base_left\) must be an \[x, y\]"),
        ({"keypoints": "six"}, "keypoints must be a list"),
        ({"visibility": [2, 2, 3, 2, 2, 2]}, r"visibility\[2\] \(stripe_top_left\): 3 is not 0"),
        ({"visibility": [2, 2, 2]}, "visibility must hold exactly 6"),
        ({"visibility": None}, "needs six visibility values"),
        ({"keypoints": None}, "needs six keypoints"),
        ({"status": "rejected"}, "needs a reject_reason"),
        ({"status": "rejected", "reject_reason": "blurry"}, "a rejected annotation has no keypoints"),
        ({"reject_reason": "blurry"}, "only allowed when status is 'rejected'"),
        ({"status": "done"}, "status: Input should be 'labeled' or 'rejected'"),
        ({"color": "green_cone"}, "color: Input should be"),
        ({"width": 0}, "width: Input should be greater than 0"),
        ({"revision": -1}, "revision: Input should be greater than or equal to 0"),
        ({"schema_version": 2}, "schema_version: Input should be 1"),
        ({"surprise": 1}, "surprise: Extra inputs are not permitted"),
        ({"updated_at": "yesterday"}, "updated_at"),
    ],
    ids=lambda v: v if isinstance(v, str) else None,
)
def test_bad_annotations_name_the_field(changes: dict, message: str) -> None:
    with pytest.raises(SchemaError, match=message):
        parse_annotation(good(**changes))


def test_nan_in_json_text_is_refused() -> None:
    text = json.dumps(good()).replace("9.5", "NaN")
    with pytest.raises(SchemaError, match=r"keypoints\[0\] \(base_left\): x=nan is not finite"):
        parse_annotation(text)


@pytest.mark.parametrize("text", [b"{", b"", b"\xff\xfe", b"[]", b"42", b'"x"', b"null"])
def test_not_an_object(text: bytes) -> None:
    with pytest.raises(SchemaError, match="JSON"):
        parse_annotation(text)


def test_tolerance_is_half_a_pixel() -> None:
    parse_annotation(good(keypoints=_with(3, [48.5, 30.0])))
    parse_annotation(good(keypoints=_with(0, [-0.5, 64.5])))
    with pytest.raises(SchemaError):
        parse_annotation(good(keypoints=_with(3, [48.51, 30.0])))


def test_not_in_crop_points_are_not_bounds_checked() -> None:
    ann = parse_annotation(good(keypoints=_with(0, [-7.0, 70.0]), visibility=[0, 2, 2, 2, 2, 2]))
    assert ann.visibility[0] == 0


def test_rejected_with_reason() -> None:
    ann = parse_annotation(good(status="rejected", reject_reason="not_a_cone", keypoints=None,
                                visibility=None))
    assert ann.status == "rejected" and ann.keypoints is None


@pytest.mark.parametrize(
    ("doc", "status", "reason"),
    [
        ({"keypoints": POINTS}, "labeled", None),
        ({"keypoints": POINTS, "status": "labeled"}, "labeled", None),
        ({"status": "rejected"}, "rejected", "other"),
        ({"status": "rejected", "keypoints": []}, "rejected", "other"),
    ],
)
def test_authors_older_files_load(doc: dict, status: str, reason: str | None) -> None:
    ann = parse_annotation(json.dumps(doc))
    assert ann.status == status
    assert ann.reject_reason == reason
    if status == "labeled":
        assert ann.visibility == [2] * 6
        assert ann.width is None  # bounds wait until the image is known


def test_older_file_with_seven_points_is_still_an_error() -> None:
    with pytest.raises(SchemaError, match="got 7"):
        parse_annotation(json.dumps({"keypoints": _seven()}))


def test_models_are_frozen() -> None:
    ann = parse_annotation(good())
    with pytest.raises(Exception, match="frozen"):
        ann.revision = 9  # type: ignore[misc]


def test_template_is_consistent() -> None:
    assert len(KEYPOINT_NAMES) == 6
    assert sorted(FLIP_IDX) == list(range(6))
    for i, j in enumerate(FLIP_IDX):
        # Mirroring swaps left and right and keeps the part of the cone.
        swapped = {"left": "right", "right": "left"}
        part, side = KEYPOINT_NAMES[i].rsplit("_", 1)
        assert KEYPOINT_NAMES[j] == f"{part}_{swapped[side]}"
    assert all(0 <= a < 6 and 0 <= b < 6 for a, b in SKELETON)
    dumped = TEMPLATE.model_dump(mode="json")
    assert dumped["keypoints"][3] == "stripe_top_right"
    assert "corner origin" in dumped["convention"]


def test_json_schema_describes_the_file() -> None:
    schema = json_schema()
    assert {"keypoints", "visibility", "status", "reject_reason"} <= set(schema["properties"])
    assert json.dumps(schema)  # serialisable as printed by `conedata schema`


def test_annotation_model_direct() -> None:
    ann = Annotation(keypoints=[tuple(p) for p in POINTS], visibility=[2] * 6, width=48, height=64)
    assert not any(math.isnan(c) for p in ann.keypoints for c in p)


@pytest.mark.parametrize("bad", [2.0, 1.0, 0.0, "2", None])
def test_visibility_is_strictly_an_integer(bad: object) -> None:
    vis = [2, 2, 2, 2, 2, bad]
    with pytest.raises(SchemaError, match=r"visibility\[5\] \(base_right\)"):
        parse_annotation(good(visibility=vis))
    # pydantic's own JSON parser (validate's fast path) refuses it too
    with pytest.raises(ValueError, match=r"visibility\[5\]"):
        Annotation.model_validate_json(json.dumps(good(visibility=vis)))


@pytest.mark.parametrize("point", [[1e308, -1e308], [2e6, 3.0], [3.0, -1e7], [10**17, 3]])
@pytest.mark.parametrize("v", [0, 2])
def test_huge_coordinates_are_refused_whatever_the_visibility(point: list, v: int) -> None:
    with pytest.raises(SchemaError, match=r"keypoints\[0\] \(base_left\)"):
        parse_annotation(good(keypoints=_with(0, point), visibility=[v, 2, 2, 2, 2, 2]))
    doc = good(keypoints=_with(0, point), visibility=[v, 2, 2, 2, 2, 2], width=None, height=None)
    with pytest.raises(SchemaError, match="past any crop"):
        parse_annotation(doc)  # no size to check against: still refused


def test_a_point_not_in_the_crop_is_stored_on_the_crop_border() -> None:
    # README: points lie in [0, W] x [0, H]; whatever a client sends for a v = 0 point, the
    # stored one is its nearest point of the crop (the build's rule, so releases agree).
    pts = _with(0, [-7.0, 70.0])
    pts[5] = [500.0, 30.0]
    ann = parse_annotation(good(keypoints=pts, visibility=[0, 2, 2, 2, 2, 0]))
    assert ann.keypoints[0] == (0.0, 64.0) and ann.keypoints[5] == (48.0, 30.0)
    assert ann.keypoints[1:5] == [tuple(p) for p in POINTS[1:5]]
    stored = json.loads(ann.to_json())
    assert stored["keypoints"][0] == [0.0, 64.0] and stored["keypoints"][5] == [48.0, 30.0]
    assert parse_annotation(ann.to_json()) == ann
    inside = parse_annotation(good(keypoints=_with(0, [3.0, 4.0]), visibility=[0, 2, 2, 2, 2, 2]))
    assert inside.keypoints[0] == (3.0, 4.0)  # already in the crop: kept as sent
