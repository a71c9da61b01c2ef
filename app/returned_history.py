"""The last time a reviewer returned each crop, so that review shows a crop fixed after a return as
such: the note, who returned it, and the points then beside the points now.

A labeler's fix clears the review, but the one writer of annotations (conedata.labels.write) has
the fix, and every version after it, carry `last_return` (the returned revision, who returned it,
when, the note): the list needs nothing but the annotation. The returned points are that revision
in `history/`, read only for the crops a list page shows (kept versions never change, so each is
read once per process).

A store written before `last_return` existed has fixes without it: the one-time marking of such
a store (app.tasks) finds them in `history/` once and records them in `index/markers.json`, which
each process reads until it finds it there.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

from conedata.labels import history
from conedata.labels.returns import is_returned, last_return_after, marked_before
from conedata.layout import history_key
from conedata.pool import bounded_map
from conedata.schema import Annotation, LastReturn, SchemaError, iso, parse_annotation
from conedata.storage import NotFound, Store

# How often a process looks for the one-time marking's record until it finds it.
LEGACY_SECONDS = 30.0


def shown(name: str, current: Annotation | None,
          legacy: dict[str, LastReturn]) -> dict[str, Any] | None:
    """What the review list says of a crop's last return (without its points): nothing while the
    stored version is itself returned (its own review says so)."""
    if current is None or is_returned(current):
        return None
    ret = current.last_return or legacy.get(name)
    if ret is None or ret.revision >= current.revision:
        return None
    return {"revision": ret.revision, "by": ret.by, "at": iso(ret.at), "note": ret.note,
            "labeler": ret.labeler}


class ReturnedPoints:
    """The points of returned versions read from `history/`, on demand, once per process; and
    the older store's fixes that carry no `last_return`."""

    def __init__(self, store: Store) -> None:
        self.store = store
        self._lock = threading.Lock()
        self._points: dict[tuple[str, int], tuple[Any, Any]] = {}
        self._legacy: dict[str, LastReturn] | None = None
        self._legacy_at = 0.0
        self._none: dict[str, LastReturn] = {}  # one object while none is found (list caches)

    def legacy(self) -> dict[str, LastReturn]:
        """The fixes the one-time marking found without `last_return` (none until it is done)."""
        with self._lock:
            if self._legacy is not None:
                return self._legacy
            if time.monotonic() - self._legacy_at < LEGACY_SECONDS:
                return self._none
            self._legacy_at = time.monotonic()
        done = marked_before(self.store)
        if done is None:
            return self._none
        found: dict[str, LastReturn] = {}
        raw = done.get("returns")
        for name, fields in (raw.items() if isinstance(raw, dict) else ()):
            try:
                found[name] = LastReturn.model_validate(fields)
            except ValueError:
                continue
        with self._lock:
            self._legacy = found
        return found

    def _read(self, name: str, revision: int) -> tuple[Any, Any]:
        plain = history_key(name, revision)
        for key in self._keys(name, revision, plain):
            try:
                ann = parse_annotation(self.store.get(key)[0])
            except (NotFound, SchemaError):
                continue
            if is_returned(ann):
                return ([list(p) for p in ann.keypoints] if ann.keypoints else None,
                        list(ann.visibility) if ann.visibility else None)
        return None, None

    def _keys(self, name: str, revision: int, plain: str) -> Iterator[str]:
        """The revision's plain key, then (only if that is not it) its other files."""
        yield plain
        yield from (v.key for v in history.versions(self.store, name)
                    if v.revision == revision and v.key != plain)

    def fill(self, items: list[dict[str, Any]]) -> None:
        """Add `keypoints` and `visibility` of the returned version to each item's last_return."""
        todo = [(i["name"], i["last_return"]["revision"]) for i in items if i.get("last_return")]
        with self._lock:
            missing = [k for k in dict.fromkeys(todo) if k not in self._points]
        for key, got in zip(missing, bounded_map(lambda k: self._read(*k), missing, 16),
                            strict=True):
            with self._lock:
                self._points[key] = got
        for item in items:
            ret = item.get("last_return")
            if ret:
                ret["keypoints"], ret["visibility"] = self._points[(item["name"],
                                                                    ret["revision"])]


def find_legacy(store: Store, annotations: list[tuple[str, Annotation]]) -> dict[str, LastReturn]:
    """The last return of each crop whose annotation was fixed after a return before versions
    carried `last_return`: one listing of `history/`, then its versions newest first until a
    returned one (the one-time marking of an older store; never a request)."""
    todo = {name: ann for name, ann in annotations
            if ann.last_return is None and not is_returned(ann) and ann.revision > 1}
    if not todo:
        return {}
    kept = history.every_version(store)

    def last(name: str) -> tuple[str, LastReturn | None]:
        for v in reversed(kept.get(name, [])):
            if v.revision >= todo[name].revision:
                continue
            try:
                ann = parse_annotation(store.get(v.key)[0])
            except (NotFound, SchemaError):
                continue
            if is_returned(ann):
                return name, last_return_after(ann)
        return name, None

    found = bounded_map(last, [n for n in todo if n in kept], 16)
    return {name: ret for name, ret in found if ret is not None}


def of_app() -> ReturnedPoints:
    """The running app's ReturnedPoints (made on first use)."""
    from flask import current_app

    from . import get_store

    got = current_app.extensions.get("returned_history")
    if got is None:
        got = current_app.extensions["returned_history"] = ReturnedPoints(get_store())
    return got
