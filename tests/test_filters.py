"""The release rules of conedata.filters: which labelled crops a build keeps (validate's own
steps are tested in test_validate.py)."""

from __future__ import annotations

import pytest

from conedata import filters
from conedata.validate import Problem


@pytest.mark.parametrize(("reasons", "drop", "kept"), [
    ([], "errors", True),
    (["geometry:left_right_swap"], "errors", True),
    (["geometry:left_right_swap"], "warnings", False),
    (["size_mismatch"], "errors", False),
    (["size_mismatch", "geometry:left_right_swap"], "warnings", False),
])
def test_the_release_rules(reasons: list[str], drop: str, kept: bool) -> None:
    assert filters.releasable([Problem(r, "annotations/a.jpg.json", "") for r in reasons], drop) == kept
    assert filters.drops("info", drop) is False


@pytest.mark.parametrize(("review", "flags", "held"), [
    (None, {}, None),
    ("accepted", {}, None),
    ("returned", {}, "returned"),
    ("returned", {"include_returned": True}, None),
    (None, {"reviewed_only": True}, "not_reviewed"),
    ("returned", {"reviewed_only": True}, "returned"),
    ("accepted", {"reviewed_only": True}, None),
])
def test_a_label_held_back_by_its_review(review: str | None, flags: dict[str, bool],
                                         held: str | None) -> None:
    got = filters.review_hold("annotations/a.jpg.json", review, **flags)
    assert (got.reason if got else None) == held
