"""The keypoint template: the six points, their order, skeleton, colours, the cone classes,
reject reasons and visibility codes, served to the UI and written into releases."""

from __future__ import annotations

from typing import Final, Literal

from pydantic import BaseModel, ConfigDict, Field

SCHEMA_VERSION: Final = 1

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
REVIEW_FIELDS: tuple[str, ...] = ("review", "edited_by", "edit_px")

# A click on the outer edge of a border pixel may land a hair outside [0, W]; half a pixel
# is the most a careful labeler can be off without meaning a point outside the crop.
BOUNDS_TOLERANCE = 0.5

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
