"""Small markers, one per crop under a prefix of its own (`returned/`, `second-due/`), that let
the app find a few crops by listing that prefix rather than every annotation. A marker is only a
hint: the annotation it points at is the truth."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable
from dataclasses import dataclass

from ..bounded_json import load_json
from ..layout import json_name
from ..storage import NotFound, PreconditionFailed, Store


@dataclass(frozen=True)
class Marker:
    """A crop's marker: whose labeling it names, when (epoch seconds) it was put, and its ETag."""

    name: str
    labeler: str | None
    at: float
    etag: str | None = None


class Markers:
    """The markers under one prefix of the layout, `key(name)` being a crop's."""

    def __init__(self, prefix: str, key: Callable[[str], str]) -> None:
        self.prefix = prefix
        self.key = key

    def mark(self, store: Store, name: str, labeler: str | None, at: float) -> None:
        store.put(self.key(name), json.dumps({"labeler": labeler, "at": at}).encode())

    def unmark(self, store: Store, name: str, etag: str | None = None) -> None:
        """Delete the marker of crop `name` (only the version `etag`, if given)."""
        with contextlib.suppress(NotFound, PreconditionFailed):
            store.delete(self.key(name), if_match=etag)

    def listed(self, store: Store) -> set[str]:
        """The names of the crops that have a marker."""
        return {name for key in store.list(self.prefix) if (name := json_name(self.prefix, key))}

    def read(self, store: Store, name: str) -> Marker | None:
        """The marker of crop `name`; None if it is gone. One that cannot be read names nobody
        (the annotation, read before the crop is handed out, says whose it is)."""
        try:
            data, etag = store.get(self.key(name))
        except NotFound:
            return None
        try:
            fields = load_json(data)
            labeler, at = fields.get("labeler"), float(fields.get("at", 0.0))
        except (ValueError, TypeError, AttributeError):
            return Marker(name, None, 0.0, etag)
        return Marker(name, labeler if isinstance(labeler, str) else None, at, etag)
