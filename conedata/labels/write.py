"""The one writer of `annotations/<name>.json`, and of the other labelings' stored versions.

Every write of an annotation (a save of the app, a review, `clean`, `restore`, `copy`, the demo)
is one sequence, kept here and nowhere else (tests/test_one_writer.py fails on any other):

1. the version it replaces is kept in `history/<name>/<revision>.json` first, so a crash in
   between leaves one version too many in history, never one too few; a write that then loses
   its condition leaves a copy of a version that is still current, which `restore` skips;
2. a returned annotation's marker under `returned/` is put before it (a crash in between leaves
   a marker whose annotation says otherwise, which the app drops when it looks), and a write
   that ends a return deletes the marker after it;
3. the put is conditional on the ETag of the version read (`If-None-Match: *` where none was);
4. a failed precondition is a `Conflict`, with the caller's message;
5. the new version carries the crop's last return (`last_return`: the replaced version's return,
   or the one it carried; a restored version goes back as it was kept), so review tells a fixed
   crop without listing `history/`; and an
   overlap crop's first labeling gets its `second-due/` marker before it (conedata.labels.overlap),
   so the app finds the crops awaiting a second labeling without listing every annotation.

History objects are written once and never changed. Two different files with one revision (a
hand-edited file, an old file without a revision) are both kept: the second one's key carries
its ETag, `<revision>.<etag>.json`. A second labeling's or a gold answer's replaced versions lie
under `history/<name>/<record>/` (`labeling`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Protocol

from ..bounded_json import load_json
from ..layout import annotation_key, annotation_name, history_key
from ..schema import Annotation
from ..storage import NotFound, PreconditionFailed, Store, md5_etag
from . import returns, second_due
from .refusals import Conflict


def revision_of(data: bytes) -> int:
    """The file's revision, 0 where it has none or cannot be read (it is kept all the same)."""
    try:
        value = load_json(data).get("revision", 0)
    except (ValueError, UnicodeDecodeError, AttributeError):
        return 0
    return value if isinstance(value, int) and not isinstance(value, bool) and value >= 0 else 0


def keep(store: Store, image: str, data: bytes) -> str:
    """Keep `data`, the version of `image`'s annotation about to be replaced; its history key."""
    revision = revision_of(data)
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


@dataclass(frozen=True)
class Written:
    """An annotation written: its ETag, the history key of the version it replaced, and what was
    written (the given annotation with its `last_return`)."""

    etag: str
    kept: str | None
    annotation: Annotation | None = None


def annotation(store: Store, name: str, new: Annotation, *, old: bytes | None,
               etag: str | None, before: Annotation | None, conflict: str,
               overlap: float = 0.0, as_kept: bool = False) -> Written:
    """Write `new` as crop `name`'s annotation over `old`, the bytes read with ETag `etag` (both
    None: there was none, and there must still be none); `before` is `old` parsed (None if it
    is not a valid annotation); `overlap`: the app's overlap fraction (its saves pass it);
    `as_kept`: `new` is a kept version put back (`restore`), with the last return it had then.
    `Conflict(conflict)` if the file changed since."""
    if (old is None) != (etag is None):  # an update without its ETag would be unconditional
        raise ValueError("give the bytes read and their ETag, or neither (a first save)")
    if not as_kept:
        new = returns.with_last_return(before, new)
    kept = keep(store, name, old) if old is not None else None
    if returns.is_returned(new):
        returns.mark(store, name, new)
    if overlap_due(name, new, before, overlap):
        second_due.mark(store, name, new)
    try:
        got = store.put(annotation_key(name), new.to_json(), if_match=etag,
                        if_none_match=etag is None)
    except PreconditionFailed:
        raise Conflict(conflict) from None
    if returns.is_returned(before) and not returns.is_returned(new):
        returns.unmark(store, name)
    return Written(got, kept, new)


def overlap_due(name: str, new: Annotation, before: Annotation | None, fraction: float) -> bool:
    """Whether this write makes `name` an overlap crop labelled once (a first labeling, or a
    labeling after a rejection): its marker goes before it. A returned crop keeps its marker
    through the return, so its fix needs none."""
    return (second_due.awaiting(new)
            and (before is None or before.status != "labeled")
            and second_due.in_overlap(name, fraction))


class Puts(Protocol):
    """The part of a Store that `create` needs (the demo writes through a smaller one)."""

    def put(self, key: str, data: bytes, *, if_match: str | None = None,
            if_none_match: bool = False) -> str: ...


def create(store: Puts, name: str, new: Annotation) -> str:
    """Write `new`, an unreviewed first labeling, as crop `name`'s annotation where there is none
    (the demo's ground truth): no version to keep, no marker. Its ETag; `Conflict` if there is
    one already."""
    if new.review is not None:
        raise ValueError("a created annotation has no review: write it with `annotation`")
    try:
        return store.put(annotation_key(name), new.to_json(), if_none_match=True)
    except PreconditionFailed:
        raise Conflict(f"{annotation_key(name)} exists already") from None


def copied(store: Store, key: str, data: bytes, *, old: bytes | None, etag: str | None) -> str:
    """Put `data`, another store's bytes of `key` (any key: `copy` writes through here), over
    `old`, the bytes read here with ETag `etag` (both None: none, and still none); an
    annotation's `old` is kept in its history first. The `returned/` markers are app state,
    not copied: the destination's app rebuilds them from its annotations (app.tasks). Its ETag;
    `Conflict` if the object changed since."""
    name = annotation_name(key)
    if name is not None and old is not None:
        keep(store, name, old)
    try:
        return store.put(key, data, if_match=etag, if_none_match=etag is None)
    except PreconditionFailed:
        raise Conflict(f"{key} changed while being copied") from None


def labeling(store: Store, key: str, new: Annotation, *, old: bytes | None, etag: str | None,
             conflict: str, kept_at: Callable[[int, str | None], str] | None = None) -> str:
    """Write `new`, a labeling that is not the annotation (a second labeling, a gold answer, a
    gold label), at `key` over `old` (read with ETag `etag`; both None: a create): `old` kept
    first at `kept_at(revision, None)`, or `kept_at(revision, etag)` if another file has that
    revision. Its ETag; `Conflict(conflict)` if it changed since, or if the version it replaces
    cannot be kept (both keys taken by other bytes, a hand edit: nothing is written)."""
    if old is not None:
        if kept_at is None:
            raise ValueError("a labeling replacing another needs where to keep it")
        revision = revision_of(old)
        for kept in (kept_at(revision, None), kept_at(revision, etag)):
            try:
                store.put(kept, old, if_none_match=True)  # before the write that replaces it
                break
            except PreconditionFailed:
                if store.get(kept)[0] == old:
                    break
        else:
            raise Conflict(f"{key}: the version it replaces cannot be kept")
    try:
        return store.put(key, new.to_json(), if_match=etag, if_none_match=etag is None)
    except PreconditionFailed:
        raise Conflict(conflict) from None
