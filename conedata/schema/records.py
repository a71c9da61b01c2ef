"""The other records a store keeps per crop: a model's prediction and where the crop came from."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .annotation import SchemaError, fail, finite, format_errors
from .template import NUM_KEYPOINTS, ConeColor


class Prediction(BaseModel):
    """A model's points for one crop, in the crop's own pixels (the annotations' convention)."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    image: str
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    keypoints: list[tuple[float, float]] = Field(min_length=NUM_KEYPOINTS, max_length=NUM_KEYPOINTS)
    confidence: list[float | None] = Field(min_length=NUM_KEYPOINTS, max_length=NUM_KEYPOINTS)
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
