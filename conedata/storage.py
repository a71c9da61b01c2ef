"""The store: a local folder or an S3 prefix, with conditional writes as the one concurrency tool.

Every save and claim in conedata is a conditional write, so this module is the only place that
knows how concurrency is made safe: S3's `If-Match` / `If-None-Match: *`, or locally an
exclusive lock file per key around a compare-then-`os.replace`. Both stores stay in this one
file (over 400 lines) so that the contract they share is read, and changed, in one place.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import http.client
import itertools
import os
import re
import threading
import time
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable
from urllib.parse import quote, unquote_plus, urlparse
from xml.etree import ElementTree

from conedata import http11, layout

MAX_KEY_LENGTH = 1024
# A folder store keeps each segment as one file or folder name, which Linux caps at 255 bytes;
# the same limit everywhere so that any key can be copied between stores.
MAX_SEGMENT_BYTES = 255
# Enough for the app's worker threads and the pipeline's concurrent copies at once.
S3_POOL_SIZE = 64
# User metadata of a conditional PUT: a token per write, so a retried write knows its own object.
WRITE_TOKEN = "conedata-write"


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

    def put(
        self,
        key: str,
        data: bytes,
        *,
        if_match: str | None = None,
        if_none_match: bool = False,
        durable: bool = True,
    ) -> str:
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


def _check_prefix(prefix: str) -> str:
    if prefix == "":
        return prefix
    check_key(prefix.rstrip("/") or "x")
    return prefix


def md5_etag(data: bytes) -> str:
    """The ETag S3 gives a single-part upload: the hex MD5 of the bytes."""
    return hashlib.md5(data, usedforsecurity=False).hexdigest()


def _norm_etag(etag: str | None) -> str | None:
    return etag.strip().strip('"') if etag else etag


def write_all(fd: int, data: bytes | memoryview) -> None:
    """Write every byte to a file descriptor (os.write may write fewer)."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _open_in(folder: Path, path: str, flags: int) -> int:
    """os.open a file of `folder` (mode 0o644), making the folder if it is missing."""
    try:
        return os.open(path, flags, 0o644)
    except FileNotFoundError:
        folder.mkdir(parents=True, exist_ok=True)
        return os.open(path, flags, 0o644)


class _NoHardLinks(Exception):
    """The folder's file system has no hard links: creates take the lock instead."""


class LocalStore:
    """A folder; conditional writes hold an exclusive flock on a lock file of the key."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root).resolve()
        self.url = str(self.root)
        self._locks = self.root / ".locks"
        self._tmp = self.root / ".tmp"
        self._safe_dirs: set[str] = set()  # folders resolved inside the root (see _folder)
        self._seq = itertools.count()  # temp file names, with the pid and thread

    def __repr__(self) -> str:
        return f"LocalStore({self.url!r})"

    def _folder(self, key: str) -> str:
        """Check the key and that its folder resolves inside the root (once per folder).

        Resolving every path (one lstat per component, in Python) costs more than the save it
        guards, so each folder is resolved once and the last
        component is never followed: reads open it with O_NOFOLLOW (a symlink takes the full
        check), and writes and deletes replace or remove a symlink itself, never its target.
        (A folder swapped for a symlink during a run is the race every path check has.)
        """
        check_key(key)
        folder, _, _ = key.rpartition("/")
        if folder not in self._safe_dirs:
            where = (self.root / folder).resolve() if folder else self.root
            if not where.is_relative_to(self.root):
                raise InvalidKey(f"key resolves outside the store: {key!r}")
            if where.is_dir():  # a folder not there yet is checked again next time
                self._safe_dirs.add(folder)
        return folder

    def _resolved(self, key: str) -> Path:
        """The full check: the path with every symlink resolved stays inside the root."""
        path = self.root / check_key(key)
        if not path.resolve().is_relative_to(self.root):
            raise InvalidKey(f"key resolves outside the store: {key!r}")
        return path

    @contextlib.contextmanager
    def _locked(self, key: str) -> Iterator[None]:
        # Keys share 4096 lock files: a new lock file (an inode) for every key ever written
        # costs more than the write it guards; two keys on one file wait briefly.
        path = f"{self._locks}/{hashlib.sha1(key.encode()).hexdigest()[:3]}"
        try:
            fd = _open_in(self._locks, path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC)
        except OSError as e:
            raise StoreUnavailable(f"cannot lock {key!r} in {self.url}: {e}") from e
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # closing the descriptor releases the flock

    def list(self, prefix: str = "", *, start_after: str | None = None) -> Iterator[str]:
        yield from self._walk(_check_prefix(prefix), start_after)

    def entries(self, prefix: str = "") -> Iterator[Entry]:
        root = self.url + "/"
        for key in self._walk(_check_prefix(prefix), None):
            yield Entry(key, os.stat(root + key).st_size)

    def _walk(self, prefix: str, start_after: str | None) -> Iterator[str]:
        """The keys under `prefix` (after `start_after`), walking only the folders the prefix
        can reach, in sorted order so listing matches S3's."""
        base, _, _ = prefix.rpartition("/")
        start = str(self.root / base if base else self.root)

        def walk(folder: str, rel: str) -> Iterator[str]:
            # A folder sorts as "name/", so the walk yields full keys in S3's order. Only the
            # sort keys are held, not one DirEntry per file, which would be a large build's peak
            # memory. One answer per entry: a
            # symlinked folder is neither walked nor sorted as a folder, it is a file.
            try:
                with os.scandir(folder) as it:
                    order = [d.name + "/" if d.is_dir(follow_symlinks=False) else d.name
                             for d in it]
                order.sort()
            except FileNotFoundError:
                return
            except OSError as e:
                raise StoreUnavailable(f"cannot list {folder} in {self.url}: {e}") from e
            if not rel:
                order = [item for item in order if not item.startswith(".")]  # .locks, .tmp
            for item in order:
                key = rel + item
                if item[-1] == "/":
                    if (key.startswith(prefix) or prefix.startswith(key)) and not (
                        start_after and key < start_after[: len(key)]
                    ):
                        yield from walk(f"{folder}/{item[:-1]}", key)
                elif key.startswith(prefix) and (start_after is None or key > start_after):
                    yield key

        yield from walk(start, base + "/" if base else "")

    def get(self, key: str) -> tuple[bytes, str]:
        data = self.read(key)
        return data, md5_etag(data)

    def read(self, key: str, *, limit: int | None = None) -> bytes:
        # get without the MD5 ETag, which nobody reading a release needs.
        self._folder(key)
        try:
            try:
                fd = os.open(f"{self.url}/{key}", os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
            except OSError as e:
                if e.errno != errno.ELOOP:
                    raise
                fd = os.open(self._resolved(key), os.O_RDONLY | os.O_CLOEXEC)
            try:
                size = os.fstat(fd).st_size
                if limit is not None and size > limit:
                    raise TooLarge(key, size)
                data = os.read(fd, size + 1)
                if len(data) != size:  # a short read, or the file grew: read to the end
                    data += b"".join(iter(lambda: os.read(fd, 1 << 20), b""))
                    if limit is not None and len(data) > limit:
                        raise TooLarge(key, len(data))
                return data
            finally:
                os.close(fd)
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
            raise NotFound(key) from None
        except OSError as e:
            raise StoreUnavailable(f"cannot read {key!r} in {self.url}: {e}") from e

    def etag(self, key: str) -> str | None:
        try:
            return self.get(key)[1]
        except NotFound:
            return None

    def put(
        self,
        key: str,
        data: bytes,
        *,
        if_match: str | None = None,
        if_none_match: bool = False,
        durable: bool = True,
    ) -> str:
        folder = self._folder(key)
        if_match = _norm_etag(if_match)
        if if_none_match and if_match is None:
            # A create needs no lock: link(2) of the finished temp file fails if the key exists.
            # Half the system calls of the locked path, each of which hands the GIL to another
            # request thread of a busy server.
            with contextlib.suppress(_NoHardLinks):
                self._write_atomic(key, folder, data, durable, create=True)
                return md5_etag(data)
        conditional = if_match is not None or if_none_match
        with self._locked(key) if conditional else contextlib.nullcontext():
            if conditional:
                current = self.etag(key)
                if if_none_match and current is not None:
                    raise PreconditionFailed(f"{key} already exists")
                if if_match is not None and current != if_match:
                    raise PreconditionFailed(f"{key} changed (ETag {current}, expected {if_match})")
            self._write_atomic(key, folder, data, durable)
        return md5_etag(data)

    def _write_atomic(self, key: str, folder: str, data: bytes, durable: bool = True, *,
                      create: bool = False) -> None:
        """Write a temp file, then move it into place (`create`: link it, only if absent)."""
        path = f"{self.url}/{key}"
        place = self._link if create else os.replace
        try:
            if folder not in self._safe_dirs:
                os.makedirs(f"{self.url}/{folder}", exist_ok=True)
            tmp = f"{self._tmp}/{os.getpid()}-{threading.get_ident()}-{next(self._seq)}"
            fd = _open_in(self._tmp, tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC)
            try:
                try:
                    os.fchmod(fd, 0o644)  # readable by the whole team, whatever the umask
                    write_all(fd, data)
                    if durable:
                        os.fsync(fd)
                finally:
                    os.close(fd)
                try:
                    place(tmp, path)  # a symlink at `path` is replaced, never followed
                except FileNotFoundError:  # the folder was removed since we last saw it
                    self._safe_dirs.discard(folder)
                    self._folder(key)
                    os.makedirs(f"{self.url}/{folder}", exist_ok=True)
                    place(tmp, path)
                if create:
                    with contextlib.suppress(OSError):
                        os.unlink(tmp)
            except BaseException:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(tmp)
                raise
        except OSError as e:
            raise StoreUnavailable(f"cannot write {path} in {self.url}: {e}") from e

    def _link(self, tmp: str, path: str) -> None:
        try:
            os.link(tmp, path)
        except FileExistsError:
            raise PreconditionFailed(f"{path[len(self.url) + 1:]} already exists") from None
        except OSError as e:
            if e.errno in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV, errno.EMLINK):
                raise _NoHardLinks(str(e)) from e
            raise

    def delete(self, key: str, *, if_match: str | None = None) -> None:
        self._folder(key)
        path = f"{self.url}/{key}"
        if_match = _norm_etag(if_match)
        with self._locked(key):
            if if_match is not None:
                current = self.etag(key)
                if current is None:
                    raise NotFound(key)
                if current != if_match:
                    raise PreconditionFailed(f"{key} changed (ETag {current}, expected {if_match})")
            try:
                os.unlink(path)  # a symlink itself, never its target
            except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
                raise NotFound(key) from None
            except OSError as e:
                raise StoreUnavailable(f"cannot delete {key!r} in {self.url}: {e}") from e

    def delete_many(self, keys: Sequence[str]) -> None:
        for key in keys:
            self._folder(key)  # every key checked before anything is removed
        for key in keys:
            with contextlib.suppress(NotFound):
                self.delete(key)


class S3Store:
    """An S3 bucket and prefix; conditional writes are S3's conditional PUT."""

    def __init__(self, client: Any, bucket: str, prefix: str = "", *, url: str | None = None):
        if prefix and not prefix.endswith("/"):
            prefix += "/"
        self.client = client
        self.bucket = bucket
        self.prefix = _check_prefix(prefix)
        self.url = url or f"s3://{bucket}/{prefix}"
        self.endpoint = client.meta.endpoint_url
        self._signed: _SignedClient | None = None
        self._signed_pid = 0
        self._signed_lock = threading.Lock()

    def __repr__(self) -> str:
        return f"S3Store({self.url!r}, endpoint={self.endpoint!r})"

    def _key(self, key: str) -> str:
        return self.prefix + check_key(key)

    def _error(self, e: Exception, key: str) -> StoreError:
        from botocore.exceptions import ClientError

        if isinstance(e, ClientError):
            code = str(e.response.get("Error", {}).get("Code", ""))
            status = e.response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0)
            return self._answer_error(key, code, status, f": {e}")
        return StoreUnavailable(f"cannot reach S3 at {self.endpoint} for {self.url}: {e}")

    def _answer_error(self, key: str, code: str, status: int, detail: str = "") -> StoreError:
        """The store error an S3 error answer means, for boto3's and the signed client's alike."""
        if code in ("NoSuchKey", "404", "NotFound") or (status == 404 and not code):
            return NotFound(key)
        if code == "NoSuchBucket":
            return NotAStore(f"bucket {self.bucket!r} does not exist at {self.endpoint}")
        if code in ("PreconditionFailed", "ConditionalRequestConflict") or status in (409, 412):
            return PreconditionFailed(f"{key}: {code or status}")
        if code in ("AccessDenied", "InvalidAccessKeyId", "SignatureDoesNotMatch") or status in (
            401,
            403,
        ):
            return StoreError(f"access to {self.url} at {self.endpoint} denied: {code or status}")
        if status >= 500 or code in ("SlowDown", "ServiceUnavailable", "InternalError"):
            return StoreUnavailable(f"S3 at {self.endpoint} failed ({code or status}) for {self.url}")
        return StoreError(f"S3 error {code or status} for {key!r} in {self.url}{detail}")

    def _call(self, key: str, fn: Any, **kwargs: Any) -> Any:
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            return fn(Bucket=self.bucket, **kwargs)
        except (ClientError, BotoCoreError) as e:
            raise self._error(e, key) from e

    def list(self, prefix: str = "", *, start_after: str | None = None) -> Iterator[str]:
        for entry in self._entries(prefix, start_after):
            yield entry.key

    def entries(self, prefix: str = "") -> Iterator[Entry]:
        yield from self._entries(prefix, None)

    def _entries(self, prefix: str, start_after: str | None) -> Iterator[Entry]:
        from botocore.exceptions import BotoCoreError, ClientError

        n = len(self.prefix)
        signed = self._signed_client()
        if signed is not None:
            for key, size, etag in signed.entries(self.prefix + _check_prefix(prefix),
                                                start_after and self.prefix + start_after):
                yield Entry(key[n:], size, _norm_etag(etag))
            return
        kwargs: dict[str, Any] = {"Bucket": self.bucket, "Prefix": self.prefix + _check_prefix(prefix)}
        if start_after:
            kwargs["StartAfter"] = self.prefix + start_after
        pages = self.client.get_paginator("list_objects_v2").paginate(**kwargs)
        try:
            for page in pages:
                for obj in page.get("Contents", []):
                    yield Entry(obj["Key"][n:], obj["Size"], _norm_etag(obj.get("ETag")))
        except (ClientError, BotoCoreError) as e:
            raise self._error(e, prefix) from e

    def get(self, key: str) -> tuple[bytes, str]:
        data, etag = self._get(key, None)
        return data, etag or md5_etag(data)

    def read(self, key: str, *, limit: int | None = None) -> bytes:
        return self._get(key, limit)[0]  # off AWS the plain signed GET

    def _get(self, key: str, limit: int | None) -> tuple[bytes, str | None]:
        """The object's bytes and the ETag its answer gave; TooLarge, unread, over `limit`."""
        from botocore.exceptions import BotoCoreError

        signed = self._signed_client()
        if signed is not None:
            try:
                status, headers, data = signed.send("GET", key, limit=limit)
            except http11.BodyTooLarge as e:
                raise TooLarge(key, e.size) from None
            signed.check(key, status, data)
            return data, _norm_etag(headers.get("etag"))
        resp = self._call(key, self.client.get_object, Key=self._key(key))
        if limit is not None and resp["ContentLength"] > limit:
            resp["Body"].close()  # before its bytes are read
            raise TooLarge(key, resp["ContentLength"])
        try:
            data = resp["Body"].read()
        except BotoCoreError as e:
            raise self._error(e, key) from e
        return data, _norm_etag(resp["ETag"])

    def _signed_client(self) -> _SignedClient | None:
        """The plain signed-request client off AWS (one per process); None on AWS and moto."""
        if not self.endpoint or "amazonaws.com" in self.endpoint:
            return None
        signed = self._signed
        if signed is None or self._signed_pid != os.getpid():
            with self._signed_lock:
                if self._signed is None or self._signed_pid != os.getpid():
                    self._signed = _SignedClient(self)
                    self._signed_pid = os.getpid()
                signed = self._signed
        return signed

    def _head(self, key: str) -> tuple[str | None, str | None] | None:
        """(ETag, write token) of the object at `key` from one HEAD; None if there is none."""
        signed = self._signed_client()
        if signed is not None:
            status, headers, _ = signed.send("HEAD", key)
            if status == 404:
                return None
            signed.check(key, status, b"")
            return _norm_etag(headers.get("etag")), headers.get(f"x-amz-meta-{WRITE_TOKEN}")
        try:
            resp = self._call(key, self.client.head_object, Key=self._key(key))
        except NotFound:
            return None
        return _norm_etag(resp.get("ETag")), resp.get("Metadata", {}).get(WRITE_TOKEN)

    def etag(self, key: str) -> str | None:
        head = self._head(key)
        return head[0] if head else None

    def put(
        self,
        key: str,
        data: bytes,
        *,
        if_match: str | None = None,
        if_none_match: bool = False,
        durable: bool = True,  # S3 acknowledges a PUT only once it is stored
    ) -> str:
        # A PUT whose answer was lost is sent again (by boto3 or the signed client), and the
        # retry then meets the object its first attempt stored and fails its condition. A token
        # per conditional write, in the object's metadata, tells that object apart.
        token = uuid.uuid4().hex if if_none_match or if_match is not None else None
        try:
            return self._put(key, data, if_match, if_none_match, token)
        except PreconditionFailed:
            stored = self._written_by(key, token)
            if stored == md5_etag(data):
                return stored
            if stored is not None:
                # This write's own object, cut short: SeaweedFS keeps an upload whose connection
                # dropped after its headers as an empty object. Nobody wrote since: replace it.
                return self.put(key, data, if_match=stored)
            raise

    def _put(self, key: str, data: bytes, if_match: str | None, if_none_match: bool,
             token: str | None) -> str:
        signed = self._signed_client()
        if signed is not None:
            cond: dict[str, str] = {}
            if if_none_match:
                cond["If-None-Match"] = "*"
            if if_match is not None:
                cond["If-Match"] = f'"{_norm_etag(if_match)}"'
            if token is not None:
                cond[f"x-amz-meta-{WRITE_TOKEN}"] = token
            status, headers, body = signed.send("PUT", key, cond, data)
            if status == 404 and if_match is not None:
                raise PreconditionFailed(f"{key} does not exist (expected ETag {if_match})")
            signed.check(key, status, body)
            return _norm_etag(headers.get("etag")) or md5_etag(data)
        kwargs: dict[str, Any] = {"Key": self._key(key), "Body": data}
        if if_none_match:
            kwargs["IfNoneMatch"] = "*"
        if if_match is not None:
            kwargs["IfMatch"] = f'"{_norm_etag(if_match)}"'
        if token is not None:
            kwargs["Metadata"] = {WRITE_TOKEN: token}
        try:
            resp = self._call(key, self.client.put_object, **kwargs)
        except NotFound:
            # S3 answers If-Match on a missing key with 404; the condition failed all the same.
            raise PreconditionFailed(f"{key} does not exist (expected ETag {if_match})") from None
        return _norm_etag(resp.get("ETag")) or md5_etag(data)

    def _written_by(self, key: str, token: str | None) -> str | None:
        """The object's ETag if this write (`token`) is what the store holds now, else None."""
        if token is None:
            return None
        head = self._head(key)
        return head[0] if head and head[1] == token else None

    def delete(self, key: str, *, if_match: str | None = None) -> None:
        if if_match is None:
            # S3 DELETE answers 204 for a missing key; look first so both stores agree.
            if self.etag(key) is None:
                raise NotFound(key)
            self._call(key, self.client.delete_object, Key=self._key(key))
            return
        try:
            signed = self._signed_client()
            if signed is None:
                self._call(key, self.client.delete_object, Key=self._key(key),
                           IfMatch=f'"{_norm_etag(if_match)}"')
            else:
                status, _, body = signed.send("DELETE", key,
                                            {"If-Match": f'"{_norm_etag(if_match)}"'})
                signed.check(key, status, body)
        except PreconditionFailed:
            # Some servers answer a missing key with 412 too; tell the two apart as locally.
            if self.etag(key) is None:
                raise NotFound(key) from None
            raise

    def delete_many(self, keys: Sequence[str]) -> None:
        for i in range(0, len(keys), 1000):  # S3's limit per DeleteObjects request
            batch = keys[i:i + 1000]
            objects = [{"Key": self._key(k)} for k in batch]
            resp = self._call(batch[0], self.client.delete_objects,
                              Delete={"Objects": objects, "Quiet": True})
            failed = resp.get("Errors") or []
            if failed:
                first = failed[0]
                raise StoreUnavailable(
                    f"cannot delete {len(failed)} of {len(batch)} objects in {self.url}: "
                    f"{first.get('Key')}: {first.get('Code')} {first.get('Message', '')}".rstrip())


class _SignedClient:
    """Plain SigV4-signed requests against an S3-compatible server (SeaweedFS, MinIO, moto's
    server), over one keep-alive `http11.Connection` per thread.

    The same requests boto3 sends, at a fraction of its client CPU per call (bench/ab_s3_store.py
    compares them), which is what the app and a build from S3 are bound by on a small machine. AWS itself, and moto's in-process mock,
    keep going through boto3.
    """

    RETRIES = 3  # as boto3's default: connection errors and 500/502/503/504

    def __init__(self, store: S3Store) -> None:
        import boto3
        from botocore.auth import S3SigV4Auth

        creds = boto3.Session().get_credentials()
        if creds is None:
            raise StoreError(f"no AWS credentials for {store.url} at {store.endpoint}")
        self.store = store
        endpoint = urlparse(store.endpoint)
        self.origin = f"{endpoint.scheme}://{endpoint.netloc}"
        self.path = f"{endpoint.path.rstrip('/')}/{quote(store.bucket)}/"
        self.signer = S3SigV4Auth(creds, "s3", store.client.meta.region_name or "us-east-1")
        config = store.client.meta.config
        self.timeouts = (config.connect_timeout or 3, config.read_timeout or 30)
        self.tls = endpoint.scheme == "https"
        self.host, self.port = endpoint.hostname or "", endpoint.port
        self._local = threading.local()

    def _connection(self) -> http11.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None or self._local.pid != os.getpid():  # never a socket from before a fork
            conn = http11.Connection(self.host, self.port, tls=self.tls,
                                     connect_timeout=self.timeouts[0],
                                     read_timeout=self.timeouts[1])
            self._local.conn, self._local.pid = conn, os.getpid()
        return conn

    def _drop(self) -> None:
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            conn.close()
        self._local.conn = None

    def send(self, method: str, key: str | None, headers: dict[str, str] | None = None,
             body: bytes = b"", query: str = "", *,
             limit: int | None = None) -> tuple[int, dict[str, str], bytes]:
        """One signed request on an object (or on the bucket, for key None, with a `query`
        already encoded as SigV4 wants it); (status, response headers, body).
        http11.BodyTooLarge if a 2xx answer's body is over `limit` bytes."""
        from botocore.awsrequest import AWSRequest

        store = self.store
        path = self.path + quote(store._key(key), safe="/~") if key is not None else self.path[:-1]
        if query:
            path += "?" + query
        req = AWSRequest(method=method, url=self.origin + path, data=body, headers=headers or {})
        self.signer.add_auth(req)
        signed = dict(req.headers.items())
        for attempt in range(self.RETRIES + 1):
            try:
                resp = self._connection().request(method, path, signed, body, limit=limit)
            except http11.BodyTooLarge:
                self._drop()  # the body is still on the wire
                raise
            except (OSError, http.client.HTTPException) as e:
                self._drop()  # a keep-alive connection the server closed, or a dead server
                if attempt == self.RETRIES:
                    raise StoreUnavailable(
                        f"cannot reach S3 at {store.endpoint} for {store.url}: {e}") from e
                time.sleep(0.2 * attempt)  # the first retry at once: usually a stale connection
                continue
            if resp.will_close:
                self._drop()
            if resp.status in (500, 502, 503, 504) and attempt < self.RETRIES:
                time.sleep(0.2 * (attempt + 1))
                continue
            return resp.status, resp.headers, resp.body
        raise AssertionError("unreachable")

    def entries(self, prefix: str, start_after: str | None) -> Iterator[tuple[str, int, str | None]]:
        """(full key, size, ETag) under `prefix` in key order, a ListObjectsV2 page at a time.

        botocore's parser runs dateutil on every timestamp, which made the listing a large part
        of a build's start on a big store; ElementTree's does not.
        """
        params = {"list-type": "2", "prefix": prefix, "encoding-type": "url"}
        if start_after:
            params["start-after"] = start_after
        while True:
            query = "&".join(f"{k}={quote(v, safe='-_.~')}" for k, v in sorted(params.items()))
            status, _, body = self.send("GET", None, query=query)
            self.check(prefix, status, body)
            try:
                root = ElementTree.fromstring(body)
            except ElementTree.ParseError as e:
                raise StoreUnavailable(f"S3 at {self.store.endpoint} answered a listing of "
                                       f"{self.store.url} that is not XML: {e}") from e
            ns = root.tag[:root.tag.find("}") + 1]  # "{...}" of S3's namespace, or none
            # As boto3 asks, keys come %-encoded ('+' a space), if the answer says it obliged.
            decode = unquote_plus if root.findtext(f"{ns}EncodingType") == "url" else str
            for item in root.iterfind(f"{ns}Contents"):
                yield (decode(item.findtext(f"{ns}Key") or ""),
                       int(item.findtext(f"{ns}Size") or 0), item.findtext(f"{ns}ETag"))
            token = root.findtext(f"{ns}NextContinuationToken")
            if root.findtext(f"{ns}IsTruncated") != "true" or not token:
                return
            params["continuation-token"] = token

    def check(self, key: str, status: int, data: bytes) -> None:
        """Nothing for a 2xx answer; the store error the S3 error answer means otherwise."""
        if 200 <= status < 300:
            return
        found = re.search(rb"<Code>([^<]*)</Code>", data or b"")
        code = found.group(1).decode(errors="replace") if found else ""
        raise self.store._answer_error(key, code, status)


def s3_client(endpoint_url: str | None = None, *, pool_size: int = S3_POOL_SIZE) -> Any:
    """A boto3 S3 client sized for concurrent work, failing fast on a dead endpoint."""
    import boto3
    from botocore.config import Config

    config = Config(
        max_pool_connections=pool_size,
        connect_timeout=3,
        read_timeout=30,
        retries={"max_attempts": 3, "mode": "standard"},
        s3={"addressing_style": "path"},
        # Signing the payload hash keeps SeaweedFS and moto happy without chunked trailers.
        request_checksum_calculation="when_required",
        response_checksum_validation="when_required",
    )
    return boto3.client("s3", endpoint_url=endpoint_url, config=config)


def require_data(store: Store) -> None:
    """Raise NotAStore unless `store` exists and holds something under cone_img/ or annotations/.

    A mistyped folder or prefix would otherwise read as an empty store: a validate with no
    problems, an empty release, a copy of nothing.
    """
    if isinstance(store, LocalStore) and not store.root.is_dir():
        raise NotAStore(f"store folder {store.root} "
                        + ("is not a folder" if store.root.exists() else "does not exist"))
    if not any(next(iter(store.list(prefix)), None) for prefix in layout.DATA_PREFIXES):
        raise NotAStore(f"{store.url} holds neither {' nor '.join(layout.DATA_PREFIXES)}: not a "
                        "conedata store (a mistyped path or prefix?)")


def open_store(url: str | os.PathLike[str], endpoint_url: str | None = None, *,
               existing: bool = False) -> Store:
    """S3Store for `s3://bucket/prefix`, LocalStore for a folder path or `file://` URL; with
    `existing`, one that must already hold a dataset (`require_data`)."""
    store = _open(os.fspath(url), endpoint_url)
    if existing:
        require_data(store)
    return store


def _open(url: str, endpoint_url: str | None) -> Store:
    parsed = urlparse(url)
    if parsed.scheme == "s3":
        if not parsed.netloc:
            raise StoreError(f"S3 URL has no bucket: {url!r}")
        return S3Store(s3_client(endpoint_url), parsed.netloc, parsed.path.lstrip("/"), url=url)
    if parsed.scheme == "file":
        return LocalStore(parsed.path)
    if parsed.scheme and len(parsed.scheme) > 1:
        raise StoreError(f"unsupported store URL {url!r}: use a folder path or s3://bucket/prefix")
    return LocalStore(url)
