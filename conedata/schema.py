"""The annotation JSON, the keypoint template and the other per-crop records (a model's
prediction, where a crop came from): the only place any of them is defined.

One module by the project's rule: the schema is one truth, and a reader finds all of it here
(the template first, then the annotation and its readable refusals, then the other records).
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any, Final, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from conedata import layout
from conedata.bounded_json import MAX_INT, load_json

SCHEMA_VERSION: Final = 1


def iso(ts: datetime | float) -> str:
    """A time as every stored record and API answer writes it: UTC to the microsecond, with a
    `Z` (`ts` a datetime in UTC, or epoch seconds)."""
    if not isinstance(ts, datetime):
        ts = datetime.fromtimestamp(ts, UTC)
    return ts.strftime("%Y-%m-%dT%H:%M:%S.%fZ")

# The authors' order (their public loader's): up the left silhouette, then down the right one.
KEYPOINT_NAMES: tuple[str, ...] = (
    "base_left",
    "stripe_bottom_left",
    "stripe_top_left",
    "stripe_top_right",
    "stripe_bottom_right",
    "base_right",
)
NUM_KEYPOINTS = len(KEYPOINT_NAMES)
# 0-based edges of the drawn skeleton: the outline plus the stripe's lower edge.
SKELETON: tuple[tuple[int, int], ...] = ((0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 0), (1, 4))
FLIP_IDX: tuple[int, ...] = (5, 4, 3, 2, 1, 0)
# Point colours for drawing (UI, report): left side warm, right side cool.
KEYPOINT_COLORS: tuple[str, ...] = (
    "#e6194b",
    "#f58231",
    "#ffe119",
    "#3cb44b",
    "#42d4f4",
    "#4363d8",
)
STRIPE_IDX: tuple[int, ...] = (1, 2, 3, 4)

# Keypoint heights as fractions of the crop height, measured up from the crop bottom
# (medians over the authors' ~88k small and ~4.8k large labelled cones), in the order
# (base, stripe bottom, stripe top). Large orange cones are labelled on their LOWER stripe;
# their base height is ours, scaled from the small cone's plate.
SMALL_CONE_HEIGHTS: tuple[float, float, float] = (0.178, 0.451, 0.703)
LARGE_CONE_HEIGHTS: tuple[float, float, float] = (0.13, 0.266, 0.428)
# The upper stripe of a large cone: not a keypoint, drawn by synth and shown on the diagram.
LARGE_CONE_UPPER_STRIPE: tuple[float, float] = (0.581, 0.742)

ConeColor = Literal["blue_cone", "yellow_cone", "orange_cone", "large_orange_cone", "unknown_cone"]
CONE_COLORS: tuple[str, ...] = (
    "blue_cone",
    "yellow_cone",
    "orange_cone",
    "large_orange_cone",
    "unknown_cone",
)
RejectReason = Literal["not_a_cone", "truncated", "occluded", "multiple_cones", "blurry", "other"]
REJECT_REASONS: tuple[str, ...] = (
    "not_a_cone",
    "truncated",
    "occluded",
    "multiple_cones",
    "blurry",
    "other",
)
Status = Literal["labeled", "rejected"]
ReviewState = Literal["accepted", "returned"]
REVIEW_STATES: tuple[str, ...] = ("accepted", "returned")
# A short note for the labeler, not an essay: the label page shows it above the crop.
REVIEW_NOTE_MAX = 500
# Fields the server writes on a review or a reviewer's edit; old files have none of them.
REVIEW_FIELDS: tuple[str, ...] = ("review", "edited_by", "edit_px", "last_return")

# A click on the outer edge of a border pixel may land a hair outside [0, W]; half a pixel
# is the most a careful labeler can be off without meaning a point outside the crop.
BOUNDS_TOLERANCE = 0.5
# No crop is a million pixels wide: a coordinate past this is a broken or hostile file, even on a
# point not in the crop (whose position is otherwise only a guess).
MAX_COORD = 1e6

VISIBLE, OCCLUDED, NOT_IN_CROP = 2, 1, 0

def point_name(i: int) -> str:
    """Keypoint `i` (0-based) as people see it: numbered 1-6 like the labeling keys, then named."""
    return f"{i + 1} {KEYPOINT_NAMES[i].replace('_', ' ')}"

class Template(BaseModel):
    """The keypoint template served to the UI and written into releases."""

    model_config = ConfigDict(frozen=True)

    schema_version: int = SCHEMA_VERSION
    keypoints: tuple[str, ...] = KEYPOINT_NAMES
    skeleton: tuple[tuple[int, int], ...] = SKELETON
    flip_idx: tuple[int, ...] = FLIP_IDX
    keypoint_colors: tuple[str, ...] = KEYPOINT_COLORS
    cone_colors: tuple[str, ...] = CONE_COLORS
    reject_reasons: tuple[str, ...] = REJECT_REASONS
    visibility: dict[int, str] = Field(
        default_factory=lambda: {2: "visible", 1: "occluded", 0: "not in crop"}
    )
    bounds_tolerance: float = BOUNDS_TOLERANCE
    small_cone_heights: tuple[float, float, float] = SMALL_CONE_HEIGHTS
    large_cone_heights: tuple[float, float, float] = LARGE_CONE_HEIGHTS
    large_cone_rule: str = "large orange cones are labelled on their lower stripe"
    convention: str = (
        "continuous, corner origin: (0, 0) is the top-left corner of the top-left pixel; "
        "pixel (row i, col j) covers [j, j+1) x [i, i+1); points lie in [0, W] x [0, H]"
    )


TEMPLATE = Template()


# The annotation file (schema_version 1).

class SchemaError(ValueError):
    """An annotation that does not follow the schema; `messages` names each field at fault."""

    def __init__(self, messages: list[str]) -> None:
        super().__init__("; ".join(messages))
        self.messages = messages

def _point_label(i: int) -> str:
    name = KEYPOINT_NAMES[i] if 0 <= i < NUM_KEYPOINTS else "?"
    return f"keypoints[{i}] ({name})"


def fail(kind: str, message: str) -> PydanticCustomError:
    return PydanticCustomError(kind, message)


def finite(v: float) -> bool:
    """math.isfinite, and False for an integer too large for a float (not an OverflowError)."""
    try:
        return math.isfinite(v)
    except OverflowError:
        return False

class Prelabel(BaseModel):
    """Where a label started from a model's prediction: accepted as it was, or corrected."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    model: str = Field(min_length=1, max_length=200)
    accepted: Literal["as_is", "corrected"]
    # Distance in crop px from each predicted point to the saved one (None: marked not in crop).
    corrections_px: list[float | None] = Field(min_length=NUM_KEYPOINTS, max_length=NUM_KEYPOINTS)
    mean_correction_px: float = Field(ge=0, le=1e6)

    @field_validator("corrections_px")
    @classmethod
    def _check_corrections(cls, value: list[float | None]) -> list[float | None]:
        if not all(c is None or (finite(c) and 0 <= c <= 1e6) for c in value):
            raise fail("prelabel_corrections", "prelabel.corrections_px must be distances >= 0")
        return value


class Review(BaseModel):
    """A reviewer's verdict on the version it is stored in: accepted, or returned with a note."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    state: ReviewState
    by: str = Field(min_length=1, max_length=100)
    at: datetime
    note: str | None = Field(default=None, max_length=REVIEW_NOTE_MAX)

    @model_validator(mode="after")
    def _returned_has_note(self) -> Review:
        if self.state == "returned" and not (self.note or "").strip():
            raise fail("review_note", "a returned crop needs a note saying what to fix")
        return self


class LastReturn(BaseModel):
    """The last return of a crop, recorded by the save that ended it (the fix, an acceptance) and
    carried by every later version: which revision was returned, by whom, when, why, and whose
    labeling it was. The returned points are that revision in `history/`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    revision: int = Field(ge=0, le=MAX_INT)
    by: str = Field(min_length=1, max_length=100)
    at: datetime
    note: str = Field(default="", max_length=REVIEW_NOTE_MAX)
    labeler: str | None = Field(default=None, max_length=100)


class Annotation(BaseModel):
    """One crop's annotation: six keypoints, or a rejection with a reason."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    schema_version: Literal[1] = SCHEMA_VERSION
    image: str | None = None
    width: int | None = Field(default=None, gt=0, le=MAX_INT)
    height: int | None = Field(default=None, gt=0, le=MAX_INT)
    status: Status = "labeled"
    keypoints: list[tuple[float, float]] | None = None
    visibility: list[Literal[0, 1, 2]] | None = None
    color: ConeColor | None = None
    reject_reason: RejectReason | None = None
    labeler: str | None = Field(default=None, max_length=100)
    source: str | None = Field(default=None, max_length=500)
    updated_at: datetime | None = None
    revision: int = Field(default=0, ge=0, le=MAX_INT)
    prelabel: Prelabel | None = None
    review: Review | None = None
    # A reviewer's edit keeps `labeler` (whose work it is) and names the reviewer here, with how
    # far each point moved from the version the reviewer replaced, in px (None: not comparable).
    edited_by: str | None = Field(default=None, max_length=100)
    edit_px: list[float | None] | None = None
    last_return: LastReturn | None = None

    @model_validator(mode="before")
    @classmethod
    def _upgrade_legacy(cls, data: Any) -> Any:
        """Read the authors' files, which hold only `keypoints` and/or `status`."""
        if not isinstance(data, dict) or "schema_version" in data:
            return data
        data = dict(data)
        data["schema_version"] = SCHEMA_VERSION
        if data.get("status") == "rejected":
            # Their rejects carry no reason and sometimes an empty point list.
            data.setdefault("reject_reason", "other")
            if not data.get("keypoints"):
                data.pop("keypoints", None)
        elif data.get("keypoints") is not None:
            data.setdefault("status", "labeled")
            if isinstance(data["keypoints"], list):
                data.setdefault("visibility", [VISIBLE] * len(data["keypoints"]))
        return data

    @field_validator("keypoints", "visibility", mode="before")
    @classmethod
    def _check_six(cls, value: Any, info: ValidationInfo) -> Any:
        """Six [x, y] pairs of finite numbers, or six visibility codes; None is left to the model."""
        if value is None:
            return value
        return _check_points(value) if info.field_name == "keypoints" else _check_visibility(value)

    @model_validator(mode="after")
    def _check_consistency(self) -> Annotation:
        if self.status == "rejected":
            if self.reject_reason is None:
                raise fail("reject_reason", "a rejected annotation needs a reject_reason")
            if self.keypoints:
                raise fail("rejected_points", "a rejected annotation has no keypoints")
            return self
        if self.reject_reason is not None:
            raise fail("reject_reason", "reject_reason is only allowed when status is 'rejected'")
        if self.keypoints is None:
            raise fail("keypoints_missing", "a labeled annotation needs six keypoints")
        if self.visibility is None:
            raise fail("visibility_missing", "a labeled annotation needs six visibility values")
        if self.width is not None and self.height is not None:
            problems = bounds_problems(self.keypoints, self.visibility, self.width, self.height)
            if problems:
                raise fail("keypoint_bounds", problems[0])
            placed = place_not_in_crop(self.keypoints, self.visibility, self.width, self.height)
            if placed != self.keypoints:
                return self.model_copy(update={"keypoints": placed})
        return self

    @property
    def name(self) -> str | None:
        """The crop's file name, the part of `image` after `cone_img/`."""
        return layout.crop_name(self.image) if self.image else None

    def to_json(self) -> bytes:
        """The bytes stored in `annotations/<image>.json` (no `prelabel` or review keys unless set)."""
        # Files without them stay byte for byte what they were before either existed.
        unset = {k for k in ("prelabel", *REVIEW_FIELDS) if getattr(self, k) is None}
        return self.model_dump_json(indent=2, exclude_none=False, exclude=unset).encode() + b"\n"


def place_not_in_crop(
    keypoints: Sequence[tuple[float, float]], visibility: Sequence[int], width: int, height: int
) -> list[tuple[float, float]]:
    """The points with each one not in the crop (v = 0) moved onto the nearest point of
    [0, W] x [0, H], as stored: every point of an annotation lies in the crop, as the README
    says, whatever a client sent for a point it says is not there (the build's rule too)."""
    return [(min(max(x, 0.0), float(width)), min(max(y, 0.0), float(height)))
            if v == NOT_IN_CROP and not (0 <= x <= width and 0 <= y <= height) else (x, y)
            for (x, y), v in zip(keypoints, visibility, strict=True)]


def _check_points(value: Any) -> Any:
    if not isinstance(value, list):
        raise fail("keypoints_type", "keypoints must be a list of six [x, y] pairs")
    if len(value) != NUM_KEYPOINTS:
        raise fail(
            "keypoints_count",
            f"keypoints must hold exactly {NUM_KEYPOINTS} points, got {len(value)}",
        )
    # The common case in a few C-level passes (this runs for every annotation read); any
    # doubt falls through to the loop below, which names the first bad value.
    if all(type(p) is list and len(p) == 2 for p in value):
        flat = [v for p in value for v in p]
        if all(type(v) is float or type(v) is int for v in flat) and all(map(finite, flat)) \
                and min(flat) >= -MAX_COORD and max(flat) <= MAX_COORD:
            return value
    for i, point in enumerate(value):
        if not isinstance(point, list | tuple) or len(point) != 2:
            raise fail("keypoint_shape", f"{_point_label(i)} must be an [x, y] pair")
        for axis, v in zip("xy", point, strict=True):
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise fail("keypoint_type", f"{_point_label(i)}: {axis}={v!r} is not a number")
            if not finite(v):
                shown = v if isinstance(v, float) else "an integer too large for a float"
                raise fail("keypoint_finite", f"{_point_label(i)}: {axis}={shown} is not finite")
            if not -MAX_COORD <= v <= MAX_COORD:
                raise fail("keypoint_range",
                           f"{_point_label(i)}: {axis}={v:g} is past any crop (|{axis}| > {MAX_COORD:g})")
    return value


def _check_visibility(value: Any) -> Any:
    if not isinstance(value, list) or len(value) != NUM_KEYPOINTS:
        raise fail("visibility_count", f"visibility must hold exactly {NUM_KEYPOINTS} values")
    for i, v in enumerate(value):
        # Strictly an integer: 2.0 or "2" is a client that does not follow the schema.
        name = KEYPOINT_NAMES[i]
        if not _is_int(v) and isinstance(v, int | float) and not isinstance(v, bool):
            raise fail("visibility_value",
                       f"visibility[{i}] ({name}): {v!r} is not an integer (0, 1 or 2)")
        if not _is_int(v) or v not in (0, 1, 2):
            raise fail(
                "visibility_value",
                f"visibility[{i}] ({name}): {v!r} is not 0 (not in crop), 1 (occluded) or 2 (visible)",
            )
    return value


def _is_int(v: Any) -> bool:
    """An int (NumPy's too), never a bool or a float that happens to be whole."""
    if isinstance(v, bool):
        return False
    try:
        operator.index(v)
    except TypeError:
        return False
    return True


def bounds_problems(
    keypoints: Sequence[tuple[float, float]],
    visibility: Sequence[int],
    width: int,
    height: int,
    tolerance: float = BOUNDS_TOLERANCE,
) -> list[str]:
    """Messages for visible or occluded points outside [0, W] x [0, H] (plus the tolerance)."""
    out = []
    for i, ((x, y), v) in enumerate(zip(keypoints, visibility, strict=True)):
        if v == NOT_IN_CROP:
            continue  # its position is a guess beyond the crop, or nothing at all
        if not -tolerance <= x <= width + tolerance:
            out.append(f"{_point_label(i)}: x={x:g} is outside the image width {width}")
        if not -tolerance <= y <= height + tolerance:
            out.append(f"{_point_label(i)}: y={y:g} is outside the image height {height}")
    return out


def format_errors(err: ValidationError) -> list[str]:
    """One line per problem, each naming its field: `keypoints: ...`."""
    lines = []
    for e in err.errors(include_url=False):
        loc = ".".join(str(p) for p in e["loc"])
        msg = e["msg"]
        # Our own messages already name the field and point; pydantic's need the location.
        if e["type"] in _OWN_TYPES or not loc:
            lines.append(msg)
        else:
            lines.append(f"{loc}: {msg}")
    return lines


_OWN_TYPES = {
    "keypoints_type",
    "keypoints_count",
    "keypoint_shape",
    "keypoint_type",
    "keypoint_finite",
    "keypoint_range",
    "visibility_count",
    "visibility_value",
    "reject_reason",
    "rejected_points",
    "keypoints_missing",
    "visibility_missing",
    "keypoint_bounds",
    "prelabel_corrections",
    "review_note",
}


def parse_annotation(data: bytes | str | dict[str, Any]) -> Annotation:
    """Validate JSON bytes, text or a dict; raise SchemaError with readable messages."""
    if isinstance(data, bytes | str):
        try:
            data = load_json(data)
        except (ValueError, UnicodeDecodeError) as e:
            raise SchemaError([f"not valid JSON: {e}"]) from None
    if not isinstance(data, dict):
        raise SchemaError([f"an annotation must be a JSON object, got {type(data).__name__}"])
    try:
        return Annotation.model_validate(data)
    except ValidationError as e:
        raise SchemaError(format_errors(e)) from None
    except (OverflowError, RecursionError) as e:  # a number or a nesting no validator can take
        raise SchemaError([f"not an annotation: {e}"]) from None


def json_schema() -> dict[str, Any]:
    """The JSON Schema of the annotation file."""
    return Annotation.model_json_schema()


# The other records a store keeps per crop.

class Prediction(BaseModel):
    """A model's points for one crop, in the crop's own pixels (the annotations' convention)."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    image: str
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    keypoints: list[tuple[float, float]] = Field(min_length=NUM_KEYPOINTS, max_length=NUM_KEYPOINTS)
    confidence: list[float | None] = Field(min_length=NUM_KEYPOINTS, max_length=NUM_KEYPOINTS)
    # Per point, the RMS error (crop px) the model's points of that confidence had on its val
    # split (conedata.predict); None for a model without that calibration.
    error_px: list[float] | None = Field(None, min_length=NUM_KEYPOINTS, max_length=NUM_KEYPOINTS)
    model: str = Field(min_length=1, max_length=200)
    created_at: datetime | None = None

    @field_validator("keypoints")
    @classmethod
    def _check_finite(cls, value: list[tuple[float, float]]) -> list[tuple[float, float]]:
        if not all(finite(x) and finite(y) for x, y in value):
            raise fail("keypoints_finite", "every predicted point must be finite")
        return value

    @field_validator("confidence")
    @classmethod
    def _check_confidence(cls, value: list[float | None]) -> list[float | None]:
        if not all(c is None or 0 <= c <= 1 for c in value):
            raise fail("confidence_range", "confidence must lie in 0..1")
        return value

    def to_json(self) -> bytes:
        """The bytes stored in `predictions/<image>.json`."""
        return self.model_dump_json(exclude_none=True).encode() + b"\n"


def parse_prediction(data: bytes | str, key: str = "prediction") -> Prediction:
    """Validate a stored prediction; SchemaError naming the key and the first fault."""
    try:
        return Prediction.model_validate_json(data)
    except ValidationError as e:
        raise SchemaError([f"{key} is not a readable prediction: {format_errors(e)[0]}"]) from None


class CropInfo(BaseModel):
    """Where a crop came from: its frame, box and the detector's colour class."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    source: str | None = Field(default=None, max_length=500)
    color: ConeColor | None = None
    frame: str | None = None
    box: tuple[int, int, int, int] | None = None
    frame_size: tuple[int, int] | None = None
    truncated: bool = False

    def to_json(self) -> bytes:
        """The bytes stored in `crops/<image>.json`."""
        return self.model_dump_json(exclude_none=True).encode() + b"\n"


def parse_crop_info(data: bytes | None) -> CropInfo | None:
    """The crop's record, or None when it is missing or unreadable (it only pre-fills fields)."""
    if not data:
        return None
    try:
        return CropInfo.model_validate_json(data)
    except ValidationError:
        return None
