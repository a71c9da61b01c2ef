"""Overlap crops: a stable fraction of crops labelled a second time, blind, for agreement figures.

Which crops: those whose name hashes below the fraction, so the set neither moves nor needs a
list as crops are added. The second labeling is stored in `second/<name>.json`; the crop's
annotation (`annotations/<name>.json`, the only file validate and build read) stays the first.
The crops awaiting theirs have a marker each (conedata.labels.second_due).
"""

from __future__ import annotations

from collections.abc import Mapping
from datetime import datetime
from typing import Any

from .. import layout
from ..schema import Annotation, SchemaError, parse_annotation
from ..storage import NotFound, Store
from . import second_due
from .saving import Saved, create_labeling
from .second_due import SALT, in_overlap

__all__ = ["SALT", "in_overlap", "read_second", "record_second"]


def record_second(store: Store, name: str, body: Mapping[str, Any], *, labeler: str,
                  size: tuple[int, int], now: datetime | None = None) -> Saved:
    """Store `labeler`'s second labeling of crop `name` (once: a second save is a Conflict); the
    crop no longer awaits it, so its marker goes."""
    saved = create_labeling(store, layout.second_key(name), name, body, labeler=labeler,
                            size=size, now=now, taken="has its second labeling already")
    second_due.unmark(store, name)
    return saved


def read_second(store: Store, name: str) -> tuple[Annotation, str] | None:
    """Crop `name`'s second labeling and its ETag; None if it has none (or an unreadable one)."""
    try:
        data, etag = store.get(layout.second_key(name))
        return parse_annotation(data), etag
    except (NotFound, SchemaError):
        return None
