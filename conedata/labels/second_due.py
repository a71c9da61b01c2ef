"""The overlap crops labelled once and awaiting their second labeling, one small marker each under
`second-due/`, so that the app finds them by listing that prefix, whose size is the number of such
crops, rather than every annotation (as `returned/` does for the returned crops).

The annotation and `second/` are the truth and the marker only a hint. The one writer of
annotations (conedata.labels.write) puts the marker before an overlap crop's first labeling (a
crash in between, or a write that then loses its condition, leaves a marker the app checks and
drops); recording the second labeling deletes it (conedata.labels.overlap), and the app deletes one
whose crop has its second labeling, is gold, or is not labelled (once the marker is old enough
that its annotation write cannot still be on its way). A returned crop keeps its marker: its fix
is labelled again.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import time
from collections.abc import Iterable
from dataclasses import dataclass

from .. import layout
from ..bounded_json import load_json
from ..layout import SECOND_DUE, json_name, second_due_key
from ..pool import bounded_map
from ..schema import Annotation
from ..storage import NotFound, PreconditionFailed, Store

SALT = b"conedata-overlap-v1"


def in_overlap(name: str, fraction: float) -> bool:
    """Whether crop `name` is in the overlap set of this `fraction` (0..1), by a hash of its name."""
    if fraction <= 0:
        return False
    digest = hashlib.sha256(SALT + layout.crop_name(name).encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64 < fraction


@dataclass(frozen=True)
class Due:
    """A marker: whose first labeling it is, when (epoch seconds) it was put, and its ETag."""

    name: str
    labeler: str | None
    at: float
    etag: str | None = None


def mark(store: Store, name: str, ann: Annotation) -> None:
    """Write the marker of crop `name`, whose first labeling `ann` is about to be written."""
    store.put(second_due_key(name),
              json.dumps({"labeler": ann.labeler, "at": time.time()}).encode())


def unmark(store: Store, name: str, etag: str | None = None) -> None:
    """Delete the marker of crop `name` (only the version `etag`, if given)."""
    with contextlib.suppress(NotFound, PreconditionFailed):
        store.delete(second_due_key(name), if_match=etag)


def listed(store: Store) -> set[str]:
    """The names of the crops that have a marker."""
    return {name for key in store.list(SECOND_DUE) if (name := json_name(SECOND_DUE, key))}


def read(store: Store, name: str) -> Due | None:
    """The marker of crop `name`; None if it is gone. One that cannot be read names nobody."""
    try:
        data, etag = store.get(second_due_key(name))
    except NotFound:
        return None
    try:
        fields = load_json(data)
        labeler, at = fields.get("labeler"), float(fields.get("at", 0.0))
    except (ValueError, TypeError, AttributeError):
        return Due(name, None, 0.0, etag)
    return Due(name, labeler if isinstance(labeler, str) else None, at, etag)


def awaiting(ann: Annotation | None) -> bool:
    """Whether an annotation is one a second labeling may follow (labelled, not returned)."""
    return (ann is not None and ann.status == "labeled"
            and not (ann.review is not None and ann.review.state == "returned"))


def mark_unmarked(store: Store, annotations: Iterable[tuple[str, Annotation]], fraction: float,
                  have: Iterable[str], done: Iterable[str]) -> list[str]:
    """Mark the overlap crops labelled once that have no marker (labelled before markers):
    `have` are the marked names, `done` those with a second labeling or gold; the names marked."""
    skip = set(have) | set(done)
    todo = [(name, ann) for name, ann in annotations
            if name not in skip and awaiting(ann) and in_overlap(name, fraction)]
    for _ in bounded_map(lambda na: mark(store, *na), todo, 16):
        pass
    return [name for name, _ in todo]
