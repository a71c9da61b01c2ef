"""Every replaced or removed annotation version, kept under `history/<image file name>/<revision>.json`.

Whoever replaces or removes `annotations/<name>.json` (a save of the app, a review, `clean`,
`restore`, `copy`) first calls `keep` with the bytes it read, then writes conditionally on their
ETag. A version is kept before the write that replaces it, so a crash in between leaves one
version too many in history, never one too few; a write that then loses its condition leaves a
copy of a version that is still current, which `restore` skips.

History objects are written once and never changed. Two different files with one revision (a
hand-edited file, an old file without a revision) are both kept: the second one's key carries
its ETag, `<revision>.<etag>.json`.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime

from conedata import returns
from conedata.bounded_json import load_json
from conedata.layout import annotation_key, crop_name, history_prefix
from conedata.schema import SchemaError, parse_annotation
from conedata.storage import NotFound, PreconditionFailed, Store, md5_etag


class HistoryError(ValueError):
    """Nothing to restore, or no such revision: the message says which."""


@dataclass(frozen=True)
class Version:
    """One kept version: its revision and key in the store."""

    revision: int
    key: str


def history_key(image: str, revision: int, etag: str | None = None) -> str:
    """`history/<name>/<revision>.json` (or `<revision>.<etag>.json` for a second file of one revision)."""
    tail = f"{revision}.{etag}" if etag else str(revision)
    return f"{history_prefix(image)}{tail}.json"


def _revision(data: bytes) -> int:
    """The file's revision, 0 where it has none or cannot be read (it is kept all the same)."""
    try:
        value = load_json(data).get("revision", 0)
    except (ValueError, UnicodeDecodeError, AttributeError):
        return 0
    return value if isinstance(value, int) and not isinstance(value, bool) and value >= 0 else 0


def keep(store: Store, image: str, data: bytes) -> str:
    """Keep `data`, the version of `image`'s annotation about to be replaced; its history key."""
    revision = _revision(data)
    key = history_key(image, revision)
    for candidate in (key, history_key(image, revision, md5_etag(data))):
        try:
            store.put(candidate, data, if_none_match=True)
            return candidate
        except PreconditionFailed:
            try:
                have, _ = store.get(candidate)
            except NotFound:  # removed between the two calls: nobody removes history, but
                store.put(candidate, data)  # if someone did, writing it again loses nothing
                return candidate
            if have == data:
                return candidate
    # Both keys taken by other bytes: an etag-named key holds exactly those bytes, so this
    # only happens if someone wrote history by hand. Keep ours under a time stamp.
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S%f")
    key = history_key(image, revision, f"{md5_etag(data)}-{stamp}")
    store.put(key, data, if_none_match=True)
    return key


def versions(store: Store, image: str) -> list[Version]:
    """The kept versions of `image`, oldest revision first."""
    prefix = history_prefix(image)
    out = []
    for key in store.list(prefix):
        head = key[len(prefix):].split(".", 1)[0]
        if key.endswith(".json") and head.isdigit():
            out.append(Version(int(head), key))
    return sorted(out, key=lambda v: (v.revision, v.key))


@dataclass(frozen=True)
class Restored:
    """What `restore` did."""

    image: str
    revision: int  # the kept version put back
    new_revision: int  # its revision as the current file
    replaced: str | None  # history key of the version it replaced, None if there was none

    def summary(self) -> str:
        text = (f"restored {annotation_key(self.image)} to revision {self.revision} "
                f"(saved as revision {self.new_revision})")
        if self.replaced:
            text += f"; the version it replaced is kept as {self.replaced}"
        return text


def restore(store: Store, image: str, revision: int | None = None) -> Restored:
    """Put a kept version of `image`'s annotation back (by default the last one replaced).

    The version goes back with the next revision number, so revisions only grow; the current
    file is kept first, so a restore can be undone by another. The write is conditional on the
    current file as read (PreconditionFailed if someone saves meanwhile).
    """
    name = crop_name(image)
    kept = versions(store, name)
    if not kept:
        raise HistoryError(f"no kept versions of {annotation_key(name)} under {history_prefix(name)}")
    try:
        current, etag = store.get(annotation_key(name))
    except NotFound:
        current, etag = None, None
    if revision is None:
        # The last one replaced that differs from what is there now (a save that lost its
        # condition may have kept a copy of the current file).
        pick = next((v for v in reversed(kept) if store.get(v.key)[0] != current), None)
        if pick is None:
            raise HistoryError(f"every kept version of {annotation_key(name)} is the current one")
    else:
        pick = next((v for v in reversed(kept) if v.revision == revision), None)
        if pick is None:
            have = ", ".join(str(v.revision) for v in kept)
            raise HistoryError(f"no revision {revision} of {annotation_key(name)} is kept "
                               f"(kept: {have})")
    data, _ = store.get(pick.key)
    try:
        ann = parse_annotation(data)
    except SchemaError as e:
        raise HistoryError(f"{pick.key} is not a valid annotation: {e}") from None
    new_revision = max(_revision(current) if current else 0, max(v.revision for v in kept)) + 1
    replaced = keep(store, name, current) if current is not None else None
    restored = ann.model_copy(update={"revision": new_revision})
    try:
        before = parse_annotation(current) if current is not None else None
    except SchemaError:
        before = None
    returns.write(store, name, before, restored, lambda: store.put(
        annotation_key(name), restored.to_json(), if_match=etag, if_none_match=etag is None))
    return Restored(name, pick.revision, new_revision, replaced)
