"""Copy a store to another (folder <-> S3), concurrently, skipping objects already identical.

Re-running a copy resumes it: an object whose destination has the same size and the same MD5
(S3's ETag of a single-part upload, or the MD5 of the local file) is skipped. Every write is
atomic on both kinds of store, so an interrupted copy leaves only whole objects behind.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field

from conedata.filters import bounded_map
from conedata.storage import Entry, LocalStore, Store, StoreError

# Short-lived labelling claims and the app's index snapshot (a cache the app rebuilds from the
# annotations) are not part of the dataset.
SKIP_PREFIXES = ("claims/", "index/")
THREADS = 32


@dataclass
class CopyResult:
    """What a copy did."""

    copied: int = 0
    skipped: int = 0
    bytes: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)

    def summary(self) -> str:
        mb = self.bytes / 2**20
        text = f"copied {self.copied} objects ({mb:.1f} MB), skipped {self.skipped} already identical"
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


def copy(src: Store, dst: Store, *, prefix: str = "", threads: int = THREADS,
         progress: Callable[[int], None] | None = None) -> CopyResult:
    """Copy every object under `prefix` from src to dst (claims and the index snapshot excluded)."""
    existing = {e.key: e for e in dst.entries(prefix)}
    entries = [e for e in src.entries(prefix) if not e.key.startswith(SKIP_PREFIXES)]
    result = CopyResult()

    def one(entry: Entry) -> tuple[str, int]:
        try:
            if identical(src, dst, entry, existing.get(entry.key)):
                return "skipped", 0
            data, _ = src.get(entry.key)
            dst.put(entry.key, data)
            return "copied", len(data)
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
        else:
            result.failed.append((entry.key, what.split(":", 1)[1]))
    return result
