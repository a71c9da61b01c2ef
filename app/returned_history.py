"""The last time a reviewer returned each crop, from its kept versions (conedata.labels.history),
so that review shows a crop fixed after a return as such: the note, who returned it, and the
points then beside the points now.

A labeler's fix clears the review, so the annotation alone says "not reviewed"; the returned
version is the one kept in `history/` when the fix replaced it. Kept versions never change, so
each is read once per process; a refresh lists `history/` and reads only the versions it has not
seen. A save in this process that replaces a returned version records it at once (`saw`).
"""

from __future__ import annotations

import threading
from dataclasses import asdict, dataclass
from typing import Any

from conedata.labels import history
from conedata.labels.returns import is_returned
from conedata.pool import bounded_map
from conedata.schema import Annotation, SchemaError, iso, parse_annotation
from conedata.storage import NotFound, Store

from .refreshed import Refreshed

SCAN_SECONDS = 15.0


@dataclass(frozen=True)
class Return:
    """A returned version of a crop's annotation: its revision, the review and the points."""

    revision: int
    by: str
    at: str
    note: str
    labeler: str | None
    keypoints: list[list[float]] | None
    visibility: list[int] | None

    @classmethod
    def of(cls, ann: Annotation) -> Return | None:
        if not is_returned(ann) or ann.review is None:
            return None
        return cls(ann.revision, ann.review.by, iso(ann.review.at), ann.review.note or "",
                   ann.labeler, [list(p) for p in ann.keypoints] if ann.keypoints else None,
                   list(ann.visibility) if ann.visibility else None)

    def body(self) -> dict[str, Any]:
        return asdict(self)


class ReturnHistory:
    """Crop name -> its last kept returned version, kept fresh by app.refreshed."""

    def __init__(self, store: Store, seconds: float = SCAN_SECONDS) -> None:
        self.store = store
        self._lock = threading.Lock()  # one scan at a time (a first call and a refresh)
        self._seen: dict[str, Return | None] = {}  # history key -> what it records
        self._last = Refreshed(self._scan, seconds, "returned crops' history")

    def last(self) -> dict[str, Return]:
        return self._last.get()

    def saw(self, name: str, replaced: Annotation | None) -> None:
        """A save in this process replaced `replaced`: if it was a return, it is the last."""
        ret = Return.of(replaced) if replaced is not None else None
        if ret is not None:
            self._last.change(lambda last: {**last, name: ret})

    def _read(self, key: str) -> Return | None:
        try:
            return Return.of(parse_annotation(self.store.get(key)[0]))
        except (NotFound, SchemaError):
            return None

    def _scan(self) -> dict[str, Return]:
        with self._lock:
            kept = history.every_version(self.store)
            new = [v.key for vs in kept.values() for v in vs if v.key not in self._seen]
            for key, got in zip(new, bounded_map(self._read, new, 16), strict=True):
                self._seen[key] = got
            last: dict[str, Return] = {}
            for name, vs in kept.items():
                for v in reversed(vs):  # the newest returned version
                    if (ret := self._seen.get(v.key)) is not None:
                        last[name] = ret
                        break
            return last


def shown(ret: Return | None, current: Annotation | None) -> dict[str, Any] | None:
    """What the review list says of a crop's last return: nothing while the stored version is
    itself returned (its own review says so)."""
    if ret is None or current is None or is_returned(current) or ret.revision >= current.revision:
        return None
    return ret.body()


def of_app() -> ReturnHistory:
    """The running app's ReturnHistory (made on first use)."""
    from flask import current_app

    from . import get_store

    got = current_app.extensions.get("returned_history")
    if got is None:
        got = current_app.extensions["returned_history"] = ReturnHistory(get_store())
    return got
