"""Review states: a reviewer accepts or returns a labelled crop.

The review is part of the annotation file (`review: {state, by, at, note}`), written like a save
(conedata.labels.write): the version it replaces is kept in history, and the write is conditional
on the ETag the reviewer saw. Who may review, and a reviewer's edit (which stays the labeler's),
are the save rules' (conedata.labels.saving). Flask-free: the API view parses the request, calls
`review_annotation` and answers.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from ..layout import annotation_key, image_key
from ..roles import REVIEWER_ROLES
from ..schema import REVIEW_NOTE_MAX, REVIEW_STATES, SchemaError, iso, parse_annotation
from ..storage import NotFound, Store, norm_etag
from . import write
from .refusals import (
    BadReview,
    Conflict,
    InvalidFile,
    NothingToReview,
    NotReviewer,
    OwnLabeling,
    PreconditionRequired,
)
from .saving import Saved


def parse_request(body: Any) -> tuple[str, str | None]:
    """`{"state": "accepted" | "returned", "note": "..."}` -> (state, note); BadReview if not."""
    if not isinstance(body, dict):
        raise BadReview("send a JSON object: {\"state\": \"accepted\" | \"returned\", \"note\": \"...\"}")
    state, note = body.get("state"), body.get("note")
    if state not in REVIEW_STATES:
        raise BadReview(f"state must be 'accepted' or 'returned', not {state!r}")
    if note is not None and not isinstance(note, str):
        raise BadReview("note must be a string")
    note = (note or "").strip() or None
    if state == "returned" and note is None:
        raise BadReview("a return needs a note saying what to fix")
    if note is not None and len(note) > REVIEW_NOTE_MAX:
        raise BadReview(f"the note has {len(note)} characters; at most {REVIEW_NOTE_MAX}")
    return state, note


def review_annotation(store: Store, name: str, body: Any, *, by: str, role: str,
                      if_match: str | None, now: datetime | None = None) -> Saved:
    """Record `by`'s review of crop `name`'s annotation, on the version whose ETag (an If-Match
    header's value, quoted or not) is `if_match`.

    Raises NotReviewer (a labeler), BadReview (state or note), PreconditionRequired (no ETag),
    NothingToReview (no annotation), InvalidFile, Conflict (it changed since it was shown), or
    OwnLabeling: nobody, admins included, accepts a crop they labelled themselves (a second pair
    of eyes is the point of review). Returning one's own crop, and accepting a crop one only
    edited as a reviewer, are allowed.
    """
    if role not in REVIEWER_ROLES:
        raise NotReviewer(f"only reviewers may accept or return crops; {by} is a {role}")
    state, note = parse_request(body)
    if_match = norm_etag(if_match) or None
    if not if_match:
        raise PreconditionRequired("send If-Match: <the annotation's ETag> as you saw it")
    key = annotation_key(name)
    try:
        data, etag = store.get(key)
    except NotFound:
        raise NothingToReview(f"no annotation for {image_key(name)} to review") from None
    if etag != if_match:
        raise Conflict(f"{image_key(name)} changed since you loaded it")
    try:
        current = parse_annotation(data)
    except SchemaError as e:
        raise InvalidFile(f"{key} is not a valid annotation ({e}); edit it first") from None
    if state == "accepted" and current.labeler == by:
        raise OwnLabeling(f"{image_key(name)} was labelled by {by}: another reviewer must accept "
                          "it (review is a second pair of eyes)")
    fields = current.model_dump(mode="json")
    fields.update(review={"state": state, "by": by, "at": iso(now or datetime.now(UTC)),
                          "note": note},
                  revision=current.revision + 1)
    reviewed = parse_annotation(fields)
    written = write.annotation(store, name, reviewed, old=data, etag=etag, before=current,
                               conflict=f"{image_key(name)} changed while saving the review")
    return Saved(written.annotation or reviewed, written.etag, False, current)
