"""A store in a local folder: conditional writes hold an exclusive flock on a lock file of the key."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import itertools
import os
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

from conedata.storage.protocol import (
    Entry,
    InvalidKey,
    NotFound,
    PreconditionFailed,
    StoreUnavailable,
    TooLarge,
    check_key,
    check_prefix,
    md5_etag,
    norm_etag,
    write_all,
)

# A temp file under .tmp/ lives for one write (write, fsync, rename): one this old belongs to a
# writer that died (kill -9, a crash) and is swept. Far beyond any live write, even on a stalled
# disk; the sweep runs on a process's first write and then at most every TMP_SWEEP_SECONDS.
TMP_MAX_AGE = 900.0
TMP_SWEEP_SECONDS = 300.0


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
        self._next_sweep: tuple[int, float] = (0, 0.0)  # (pid, monotonic time) of the next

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
        yield from self._walk(check_prefix(prefix), start_after)

    def entries(self, prefix: str = "") -> Iterator[Entry]:
        root = self.url + "/"
        for key in self._walk(check_prefix(prefix), None):
            st = os.stat(root + key)
            yield Entry(key, st.st_size, stamp=f"{st.st_ino}:{st.st_mtime_ns}:{st.st_size}")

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

    def put(self, key: str, data: bytes, *, if_match: str | None = None,
            if_none_match: bool = False, durable: bool = True) -> str:
        folder = self._folder(key)
        if_match = norm_etag(if_match)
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

    def sweep_tmp(self, older_than: float = TMP_MAX_AGE) -> int:
        """Delete the temp files under .tmp/ last written more than `older_than` seconds ago
        (left by a writer that died); how many. Any number of processes may sweep at once."""
        cutoff = time.time() - older_than
        swept = 0
        try:
            with os.scandir(self._tmp) as it:
                for entry in it:
                    with contextlib.suppress(OSError):  # gone meanwhile: its write finished
                        if entry.stat(follow_symlinks=False).st_mtime < cutoff:
                            os.unlink(entry.path)
                            swept += 1
        except FileNotFoundError:
            pass
        except OSError as e:
            raise StoreUnavailable(f"cannot sweep {self._tmp}: {e}") from e
        return swept

    def _maybe_sweep(self) -> None:
        """Sweep .tmp/ on this process's first write, then at most every TMP_SWEEP_SECONDS."""
        pid, due = self._next_sweep
        now = time.monotonic()
        if pid == os.getpid() and now < due:
            return
        self._next_sweep = (os.getpid(), now + TMP_SWEEP_SECONDS)
        with contextlib.suppress(StoreUnavailable):  # the write says what is wrong, if anything
            self.sweep_tmp()

    def _write_atomic(self, key: str, folder: str, data: bytes, durable: bool = True, *,
                      create: bool = False) -> None:
        """Write a temp file, then move it into place (`create`: link it, only if absent)."""
        self._maybe_sweep()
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
        if_match = norm_etag(if_match)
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
