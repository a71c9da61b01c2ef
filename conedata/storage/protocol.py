"""What every store is: the Store protocol, its errors, keys and ETags.

Every save and claim in conedata is a conditional write, so this contract is the one place that
says what a store promises; `local` and `s3` keep it.
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

MAX_KEY_LENGTH = 1024
# A folder store keeps each segment as one file or folder name, which Linux caps at 255 bytes;
# the same limit everywhere so that any key can be copied between stores.
MAX_SEGMENT_BYTES = 255


class StoreError(Exception):
    """Base of every store error."""


class NotFound(StoreError, KeyError):
    """No object under that key."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "not found"


class PreconditionFailed(StoreError):
    """A conditional write lost: the object changed, or exists when it should not."""


class StoreUnavailable(StoreError):
    """The store cannot be reached (endpoint down, timeouts, I/O failure)."""


class NotAStore(StoreError):
    """The store named does not exist, or holds none of a conedata store's data: bad input."""


class InvalidKey(StoreError, ValueError):
    """A key that could escape the store's root or prefix."""


class TooLarge(StoreError):
    """An object over the size a reader allows (none of it was read)."""

    def __init__(self, key: str, size: int) -> None:
        super().__init__(f"{key}: {size} bytes")
        self.key, self.size = key, size


@dataclass(frozen=True)
class Entry:
    """One listed object; `etag` is None where listing cannot know it without reading."""

    key: str
    size: int
    etag: str | None = None
    # Where there is no ETag (a folder): the file's inode, modification time and size, which
    # change when a save replaces it.
    stamp: str | None = None

    @property
    def version(self) -> str | None:
        """What changes when the object does, as the listing tells it (None: it cannot)."""
        return self.etag or self.stamp


@runtime_checkable
class Store(Protocol):
    """A flat key space of bytes with conditional writes."""

    url: str

    def list(self, prefix: str = "", *, start_after: str | None = None) -> Iterator[str]:
        """Keys under `prefix` in lexicographic order, streamed page by page."""
        ...

    def entries(self, prefix: str = "") -> Iterator[Entry]:
        """Like `list`, with sizes (and ETags where cheap)."""
        ...

    def get(self, key: str) -> tuple[bytes, str]:
        """The object's bytes and ETag; NotFound if missing."""
        ...

    def read(self, key: str, *, limit: int | None = None) -> bytes:
        """The object's bytes only, by the cheapest path the store has; NotFound if missing,
        TooLarge if it has more than `limit` bytes."""
        ...

    def etag(self, key: str) -> str | None:
        """The current ETag, or None if there is no object."""
        ...

    def put(self, key: str, data: bytes, *, if_match: str | None = None,
            if_none_match: bool = False, durable: bool = True) -> str:
        """Write and return the new ETag; PreconditionFailed if a condition does not hold.

        `durable=False` lets a store skip flushing to disk for data that may be lost in a
        crash (claims: a lost claim costs a retry; the save it guards is conditional itself).
        """
        ...

    def delete(self, key: str, *, if_match: str | None = None) -> None:
        """Remove the object; NotFound if missing, PreconditionFailed on a stale ETag."""
        ...

    def delete_many(self, keys: Sequence[str]) -> None:
        """Remove every one of `keys` that exists, without conditions, in as few requests as
        the store allows; a missing key is not an error."""
        ...


_CONTROL = re.compile(r"[\x00-\x1f]")


def check_key(key: str) -> str:
    """Return `key` if it is a safe relative key, else raise InvalidKey."""
    if not isinstance(key, str) or not key:
        raise InvalidKey("empty key")
    if len(key) > MAX_KEY_LENGTH:
        raise InvalidKey(f"key longer than {MAX_KEY_LENGTH} characters")
    if "\x00" in key or "\\" in key:
        raise InvalidKey(f"key contains a NUL or backslash: {key!r}")
    if key.startswith("/") or (len(key) > 1 and key[1] == ":"):
        raise InvalidKey(f"key is absolute: {key!r}")
    parts = key.split("/")
    if any(p in ("", ".", "..") for p in parts):
        raise InvalidKey(f"key has an empty, '.' or '..' segment: {key!r}")
    if any(len(p.encode("utf-8", "surrogatepass")) > MAX_SEGMENT_BYTES for p in parts):
        raise InvalidKey(f"key has a name longer than {MAX_SEGMENT_BYTES} bytes")
    if parts[0].startswith("."):
        raise InvalidKey(f"key starts with a reserved '.' folder: {key!r}")
    if _CONTROL.search(key):
        raise InvalidKey(f"key contains control characters: {key!r}")
    return key


def check_prefix(prefix: str) -> str:
    """Return `prefix` ("" or a safe key, perhaps ending in "/"), else raise InvalidKey."""
    if prefix == "":
        return prefix
    check_key(prefix.rstrip("/") or "x")
    return prefix


def md5_etag(data: bytes) -> str:
    """The ETag S3 gives a single-part upload: the hex MD5 of the bytes."""
    return hashlib.md5(data, usedforsecurity=False).hexdigest()


def norm_etag(etag: str | None) -> str | None:
    """An ETag without its quotes, spaces and weak `W/` mark, as stores compare them (and as an
    `If-Match` header's value, quoted or not, names a stored version)."""
    return etag.strip().removeprefix("W/").strip().strip('"') if etag else etag


def write_all(fd: int, data: bytes | memoryview) -> None:
    """Write every byte to a file descriptor (os.write may write fewer)."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]
