"""Geometry warnings for the API, review and the labeling page (conedata.geometry rules)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from conedata import geometry
from conedata.schema import Annotation

SWAP_CODE = "left_right_swap"


def report(
    keypoints: Sequence[tuple[float, float]],
    visibility: Sequence[int],
    width: int | None,
    height: int | None,
    color: str | None = None,
) -> dict[str, Any]:
    """`{"ok", "score", "warnings": [...], "swap"}` for six points."""
    out = geometry.report(keypoints, visibility, width, height, color)
    out["swap"] = any(w["code"] == SWAP_CODE for w in out["warnings"])
    return out


def warnings_for(ann: Annotation) -> list[dict[str, Any]]:
    """The geometry warnings of a labelled annotation ([] for rejects)."""
    if ann.status != "labeled" or not ann.keypoints or not ann.visibility:
        return []
    return report(list(ann.keypoints), list(ann.visibility), ann.width, ann.height, ann.color)[
        "warnings"
    ]
