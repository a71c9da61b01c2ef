"""The typed refusals of a write the rules do not allow (a save, a review, a second labeling).

Each class carries the HTTP status the API answers with; `conedata.labels.saving` and
`conedata.labels.review` raise them, the views catch `SaveRefused` and answer `status` and `message`.
"""

from __future__ import annotations

from typing import Any


class SaveRefused(Exception):
    """A write the rules refuse; `status` is the HTTP status the API answers with."""

    status = 400

    def __init__(self, message: str, **extra: Any) -> None:
        super().__init__(message)
        self.message = message
        self.extra = extra

    def __init_subclass__(cls, status: int = 400, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.status = status


class BadReview(SaveRefused, status=400):
    """A review whose state or note the rules cannot take."""


class NotYours(SaveRefused, status=403):
    """A labeler editing a crop another labeler saved (only reviewers may)."""


class NotReviewer(SaveRefused, status=403):
    """A labeler accepting or returning a crop (only reviewers may)."""


class OwnLabeling(SaveRefused, status=403):
    """A reviewer accepting their own labeling (review is a second pair of eyes)."""


class NothingToReview(SaveRefused, status=404):
    """No annotation to review."""


class ClaimedByOther(SaveRefused, status=409):
    """Another labeler holds a live claim on the crop."""


class InvalidFile(SaveRefused, status=409):
    """The stored file is not a valid annotation: edit it first."""


class Conflict(SaveRefused, status=412):
    """The stored annotation is not the one the save was based on."""


class PreconditionRequired(SaveRefused, status=428):
    """The write names no version it is based on (no If-Match or If-None-Match)."""
