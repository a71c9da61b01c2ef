"""The crops a reviewer returned, one small marker each under `returned/`, so that the app finds
them by listing that prefix rather than every annotation.

The annotation's review is the truth and the marker only a hint. The one writer of annotations
(conedata.labels.write) puts the marker before an annotation that is returned (a crash in between
leaves a marker whose annotation says otherwise, which the app drops when it looks) and deletes it
after a write that ends a return (a labeler's fix, a reviewer's acceptance).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable

from conedata.bounded_json import load_json

from ..layout import MARKERS_DONE, RETURNED, returned_key
from ..pool import bounded_map
from ..schema import Annotation, LastReturn
from ..storage import NotFound, Store
from .markers import Marker, Markers

Returned = Marker  # a returned crop's marker: whose labeling, when it was returned
MARKERS = Markers(RETURNED, returned_key)


def is_returned(ann: Annotation | None) -> bool:
    return ann is not None and ann.review is not None and ann.review.state == "returned"


def open_to_anyone(ann: Annotation | None, grace: float | None, now: float | None = None) -> bool:
    """Whether `ann` was returned more than `grace` seconds ago, so that any labeler may take it
    over (its own labeler did not fix it in time); never when `grace` is None."""
    if grace is None or not is_returned(ann) or ann is None or ann.review is None:
        return False
    return (time.time() if now is None else now) - ann.review.at.timestamp() > grace


def last_return_after(before: Annotation | None) -> LastReturn | None:
    """The `last_return` a version replacing `before` carries: `before`'s own return if it was
    returned, else the one `before` carried (so a fix, and every edit after it, says what the
    last return was without a look at `history/`)."""
    if before is None:
        return None
    if is_returned(before) and before.review is not None:
        return LastReturn(revision=before.revision, by=before.review.by, at=before.review.at,
                          note=before.review.note or "", labeler=before.labeler)
    return before.last_return


def with_last_return(before: Annotation | None, new: Annotation) -> Annotation:
    """`new` carrying the last return as of `before` (the one writer calls this on every write)."""
    last = last_return_after(before)
    return new if new.last_return == last else new.model_copy(update={"last_return": last})


def marked_before(store: Store) -> dict[str, object] | None:
    """What the one-time marking of an older store recorded (app.tasks), None if not done yet."""
    try:
        data, _ = store.get(MARKERS_DONE)
        got = load_json(data)
    except NotFound:
        return None
    except ValueError:
        return None  # unreadable: done again, which rewrites it
    return got if isinstance(got, dict) else None


def record_marked(store: Store, done: dict[str, object]) -> None:
    """Record that the store's markers were made for every annotation (see `marked_before`)."""
    store.put(MARKERS_DONE, json.dumps(done, sort_keys=True).encode())


def mark(store: Store, name: str, ann: Annotation) -> None:
    """Write the marker of `ann`, an annotation of crop `name` that a reviewer returned."""
    MARKERS.mark(store, name, ann.labeler, ann.review.at.timestamp() if ann.review else 0.0)


unmark, listed, read = MARKERS.unmark, MARKERS.listed, MARKERS.read


def mark_unmarked(store: Store, annotations: Iterable[tuple[str, Annotation]],
            have: Iterable[str]) -> int:
    """Mark the returned annotations that have no marker (written before markers, or by hand);
    how many were marked."""
    known = set(have)
    todo = [(name, ann) for name, ann in annotations if name not in known and is_returned(ann)]
    for _ in bounded_map(lambda na: mark(store, *na), todo, 16):
        pass
    return len(todo)
