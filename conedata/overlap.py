"""Overlap crops: a stable fraction of crops labelled a second time, blind, for agreement figures.

Which crops: those whose name hashes below the fraction, so the set neither moves nor needs a
list as crops are added. The second labeling is stored in `second/<name>.json`; the crop's
annotation (`annotations/<name>.json`, the only file validate and build read) stays the first.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from datetime import UTC, datetime
from typing import Any

from . import layout
from .saving import Conflict, Saved, iso
from .schema import parse_annotation
from .storage import PreconditionFailed, Store

SALT = b"conedata-overlap-v1"
FIELDS = ("status", "keypoints", "visibility", "color", "reject_reason")


def in_overlap(name: str, fraction: float) -> bool:
    """Whether crop `name` is in the overlap set of this `fraction` (0..1), by a hash of its name."""
    if fraction <= 0:
        return False
    digest = hashlib.sha256(SALT + layout.crop_name(name).encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64 < fraction


def record_second(store: Store, name: str, body: Mapping[str, Any], *, labeler: str,
                  size: tuple[int, int], now: datetime | None = None) -> Saved:
    """Store `labeler`'s second labeling of crop `name` (once: a second save is a Conflict)."""
    fields = {k: v for k, v in body.items() if k in FIELDS}
    fields.update(schema_version=1, image=layout.image_key(name), width=size[0], height=size[1],
                  labeler=labeler, updated_at=iso(now or datetime.now(UTC)), revision=1)
    ann = parse_annotation(fields)
    try:
        etag = store.put(layout.second_key(name), ann.to_json(), if_none_match=True)
    except PreconditionFailed:
        raise Conflict(f"{layout.image_key(name)} has its second labeling already") from None
    return Saved(ann, etag, True)
