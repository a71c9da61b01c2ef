"""Copy a store to another (folder <-> S3), concurrently, skipping objects already identical.

Re-running a copy resumes it: an object whose destination has the same size and the same MD5
(S3's ETag of a single-part upload, or the MD5 of the local file) is skipped. Every write is
atomic on both kinds of store, so an interrupted copy leaves only whole objects behind.

An object that differs in the destination is replaced only where that loses nothing: never a
crop's pixels (annotations were made on them), never an annotation at least as new as the
source's (labelers may have saved it there since), and only if it did not change meanwhile
(`If-Match`). What is left is listed as kept. `history/` is copied like the rest, and never
rewritten; an annotation the copy replaces in the destination is kept in its history first
(every object is written by conedata.labels.write.copied, the one writer of annotations).
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field

from conedata import layout
from conedata.labels import write
from conedata.labels.refusals import Conflict
from conedata.pool import bounded_map
from conedata.schema import SchemaError, parse_annotation
from conedata.storage import Entry, LocalStore, NotFound, Store, StoreError

THREADS = 32


@dataclass
class CopyResult:
    """What a copy did."""

    copied: int = 0
    skipped: int = 0
    bytes: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    kept: list[tuple[str, str]] = field(default_factory=list)  # differ in dst, left: (key, why)

    def summary(self) -> str:
        mb = self.bytes / 2**20
        text = f"copied {self.copied} objects ({mb:.1f} MB), skipped {self.skipped} already identical"
        if self.kept:
            text += (f", kept {len(self.kept)} that differ in the destination:\n"
                     + "\n".join(f"  {k}: {why}" for k, why in self.kept[:20]))
        if self.failed:
            text += f", {len(self.failed)} FAILED:\n" + "\n".join(f"  {k}: {e}" for k, e in self.failed[:20])
        return text


def _md5(data: bytes) -> str:
    return hashlib.md5(data, usedforsecurity=False).hexdigest()


def _plain(etag: str | None) -> str | None:
    """An ETag that is the MD5 of the bytes (multipart ETags, with a '-', are not)."""
    return etag if etag and "-" not in etag else None


def _md5_of(store: Store, entry: Entry) -> str | None:
    """The object's MD5: from the listing, or by reading a local file (cheap)."""
    if _plain(entry.etag):
        return entry.etag
    if isinstance(store, LocalStore):
        try:
            return _md5(store.get(entry.key)[0])
        except StoreError:
            return None
    return None


def identical(src: Store, dst: Store, entry: Entry, have: Entry | None) -> bool:
    """Whether dst already holds exactly the bytes of src's object."""
    if have is None or have.size != entry.size:
        return False
    a, b = _md5_of(src, entry), _md5_of(dst, have)
    if a and b:
        return a == b
    # Two multipart uploads: equal ETags mean the same parts; anything else is copied again.
    return bool(entry.etag and entry.etag == have.etag)


def check_apart(src: Store, dst: Store) -> None:
    """ValueError if one folder store is inside the other: each run would copy the earlier copy
    again, one folder deeper."""
    if isinstance(src, LocalStore) and isinstance(dst, LocalStore) and src.root != dst.root and (
            dst.root.is_relative_to(src.root) or src.root.is_relative_to(dst.root)):
        raise ValueError(f"{dst.root} and {src.root} are one inside the other: copy to a "
                         "folder outside the store")


def copy(src: Store, dst: Store, *, prefix: str = "", threads: int = THREADS,
         progress: Callable[[int], None] | None = None,
         listed: Callable[[int], None] | None = None) -> CopyResult:
    """Copy every object under `prefix` from src to dst (claims and the index snapshot excluded);
    `listed(n)` is told how many objects there are to look at, `progress(1)` after each."""
    check_apart(src, dst)
    existing = {e.key: e for e in dst.entries(prefix)}
    entries = [e for e in src.entries(prefix) if not e.key.startswith(layout.APP_STATE)]
    if listed:
        listed(len(entries))
    result = CopyResult()

    def one(entry: Entry) -> tuple[str, int]:
        try:
            if identical(src, dst, entry, existing.get(entry.key)):
                return "skipped", 0
            data, _ = src.get(entry.key)
            look = entry.key in existing  # not listed: created below only if still not there
            for _ in range(3):  # the destination may change under us; then look again
                have: bytes | None = None
                etag: str | None = None
                if look:
                    with contextlib.suppress(NotFound):
                        have, etag = dst.get(entry.key)
                look = True
                if have == data:
                    return "skipped", 0
                why = None if have is None else keeps(entry.key, data, have)
                if why:
                    return f"kept:{why}", 0
                try:  # an annotation's replaced version kept in history first
                    write.copied(dst, entry.key, data, old=have, etag=etag)
                    return "copied", len(data)
                except Conflict:
                    continue
            return "kept:it changed in the destination while being copied", 0
        except StoreError as e:
            return f"failed:{e}", 0

    for entry, (what, size) in zip(entries, bounded_map(one, entries, threads), strict=True):
        if progress:
            progress(1)
        if what == "copied":
            result.copied += 1
            result.bytes += size
        elif what == "skipped":
            result.skipped += 1
        elif what.startswith("kept:"):
            result.kept.append((entry.key, what[len("kept:"):]))
        else:
            result.failed.append((entry.key, what.split(":", 1)[1]))
    return result


def keeps(key: str, new: bytes, old: bytes) -> str | None:
    """Why the destination's `old` bytes of `key` must not be replaced by `new`, if they must not."""
    if key.startswith(layout.IMAGES):
        return "a crop with other pixels (its annotation was made on them); delete it to replace it"
    if key.startswith(layout.HISTORY):
        return "a kept version of an annotation: history is never rewritten"
    if key.startswith(layout.ANNOTATIONS):
        try:
            have = parse_annotation(old)
        except SchemaError:
            return None  # not a labeler's work: no save of the app writes an invalid annotation
        try:
            revision = parse_annotation(new).revision
        except SchemaError:
            return "the source's annotation is not valid"
        if have.revision >= revision:
            return (f"revision {have.revision} here, {revision} in the source: saved here since "
                    f"(by {have.labeler or 'someone'})")
    return None
