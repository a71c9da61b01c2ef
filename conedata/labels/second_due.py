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

import hashlib
import time
from collections.abc import Iterable

from .. import layout
from ..layout import SECOND_DUE, second_due_key
from ..pool import bounded_map
from ..schema import Annotation
from ..storage import Store
from . import returns
from .markers import Marker, Markers

SALT = b"conedata-overlap-v1"


def in_overlap(name: str, fraction: float) -> bool:
    """Whether crop `name` is in the overlap set of this `fraction` (0..1), by a hash of its name."""
    if fraction <= 0:
        return False
    digest = hashlib.sha256(SALT + layout.crop_name(name).encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64 < fraction


Due = Marker  # whose first labeling it is, when it was put
MARKERS = Markers(SECOND_DUE, second_due_key)


def mark(store: Store, name: str, ann: Annotation) -> None:
    """Write the marker of crop `name`, whose first labeling `ann` is about to be written."""
    MARKERS.mark(store, name, ann.labeler, time.time())


unmark, listed, read = MARKERS.unmark, MARKERS.listed, MARKERS.read


def awaiting(ann: Annotation | None) -> bool:
    """Whether an annotation is one a second labeling may follow (labelled, not returned)."""
    return ann is not None and ann.status == "labeled" and not returns.is_returned(ann)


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
