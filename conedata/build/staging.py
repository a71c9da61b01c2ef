"""Where a release is made and how it takes the place of the one before: staged in
`<out>.partial`, swapped in by one atomic exchange announced in a journal, so that --out always
holds a whole release and the next build finishes a swap that a kill cut short."""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import glob
import json
import os
import tempfile
import zipfile
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from conedata.build.config import BuildError
from conedata.storage import LocalStore, Store

STAGE_MARK = ".conedata-stage"  # in <out>.partial while a build fills it: only such is deleted

# Beside the release, named after it (the parent folder holds nothing else of ours):
# <out>.partial (the stage, marked by STAGE_MARK), .<out>.swap (the journal of a swap under
# way), .<out>.lock, .<out>.ledger-* (the build's scratch ledger), <out>.zip.partial.
def stage_of(out: Path) -> Path:
    return out.with_name(out.name + ".partial")


def new_stage(out: Path) -> Path:
    """An empty, marked stage for the release `out` (what a dead build left there goes)."""
    stage = stage_of(out)
    if stage.exists() and not (stage / STAGE_MARK).exists():
        raise BuildError(f"{stage} is in the way: a build stages the release there, and "
                         "this folder is not one a build left behind; move it")
    remove_tree(stage)  # what an interrupted build left: perhaps a whole release
    stage.mkdir(parents=True)
    (stage / STAGE_MARK).touch()
    return stage


def discard_stage(out: Path) -> None:
    """Delete the stage and partial zip of a build that failed."""
    remove_tree(stage_of(out))
    zip_partial(out).unlink(missing_ok=True)


def staged_files(stage: Path) -> list[str]:
    """The release files in the stage (for its zip)."""
    return [str(p.relative_to(stage)) for p in stage.rglob("*")
            if p.is_file() and p.name != STAGE_MARK]


def swap_in(out: Path, with_zip: bool) -> Swapped:
    """Put the staged release (and its zip) at `out`, the earlier one deleted."""
    new = _ident(stage_of(out))
    _write_journal(out, {"new": new, "zip": with_zip})
    try:
        return _finish_swap(out)
    except BaseException:
        if _ident(out) != new:  # the swap failed before it began: the stage goes
            with contextlib.suppress(OSError):
                discard_stage(out)
                _journal(out).unlink(missing_ok=True)
        raise


def zip_of(out: Path) -> Path:
    return out.with_name(out.name + ".zip")


def zip_partial(out: Path) -> Path:
    return out.with_name(out.name + ".zip.partial")


def _journal(out: Path) -> Path:
    return out.with_name(f".{out.name}.swap")


@contextlib.contextmanager
def only_build_of(out: Path) -> Iterator[None]:
    """Hold the lock of `out` (a second build of it meanwhile is refused). The lock goes with
    the process that holds it, so what a killed build left is known to be dead here."""
    out.parent.mkdir(parents=True, exist_ok=True)
    path = out.with_name(f".{out.name}.lock")
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise BuildError(f"another build is writing {out} (it holds {path})") from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:  # not a lock file its holder unlinked as we opened it
            break
        os.close(fd)
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)  # while still held: the next build makes its own
        os.close(fd)


def clean_after_dead_builds(out: Path) -> None:
    """Finish a swap a killed build began; delete the scratch ledgers and partial zips that
    builds of `out` left (with the lock held, no live build of `out` owns them)."""
    if _journal(out).exists():
        _finish_swap(out)
    pattern = glob.escape(f".{out.name}.") + "*"
    for path in out.parent.glob(pattern):
        tail = path.name[len(out.name) + 2:]
        if tail.startswith(("ledger-", "replaced-")):
            with contextlib.suppress(OSError):  # reported when it was left; tried again next time
                remove_tree(path)
    zip_partial(out).unlink(missing_ok=True)


def _write_journal(out: Path, state: dict[str, Any]) -> None:
    tmp = out.with_name(f".{out.name}.swap.tmp")
    tmp.write_text(json.dumps(state))
    os.replace(tmp, _journal(out))


@dataclass
class Swapped:
    stale_zip: str | None = None
    leftover: str | None = None


def _ident(path: Path) -> list[int] | None:
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return [st.st_dev, st.st_ino]


def _finish_swap(out: Path) -> Swapped:
    """Carry out (or finish) the swap the journal describes: the stage it names takes the
    place of --out, the earlier release is deleted, then its zip is put in place."""
    try:
        state = json.loads(_journal(out).read_text())
        new, with_zip = list(state["new"]), bool(state["zip"])
    except (OSError, ValueError, KeyError, TypeError):  # a journal cut short: no swap began
        _journal(out).unlink(missing_ok=True)
        return Swapped()
    stage, target, done = stage_of(out), zip_of(out), Swapped()
    if _ident(stage) == new:  # not swapped yet
        (stage / STAGE_MARK).unlink(missing_ok=True)
        if is_release_zip(target):
            # The earlier release's archive goes first: never beside the new release.
            target.unlink()
            done.stale_zip = None if with_zip else str(target)
        if out.exists():
            _exchange(stage, out)  # now `stage` holds the earlier release
        else:
            os.rename(stage, out)
    if _ident(out) == new:
        if with_zip and zip_partial(out).exists():
            os.replace(zip_partial(out), target)
        try:
            if stage.exists():
                remove_tree(stage)
        except OSError as e:
            # Out of the stage's way, where the next build tries again.
            aside = Path(tempfile.mkdtemp(prefix=f".{out.name}.replaced-", dir=out.parent))
            os.replace(stage, aside)
            done.leftover = f"{aside} ({e})"
    _journal(out).unlink(missing_ok=True)
    return done


RENAME_EXCHANGE = 2  # <linux/fs.h>
AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> None:
    """Swap the names of two folders in one step (Linux renameat2); elsewhere, or on a file
    system without it, in two renames that a rerun completes if they are cut between."""
    rename2 = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if rename2 is not None:
        if rename2(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
            return
        err = ctypes.get_errno()
        if err not in (errno.EINVAL, errno.ENOSYS):
            raise OSError(err, os.strerror(err), str(b))
    aside = Path(tempfile.mkdtemp(prefix=f".{b.name}.replaced-", dir=b.parent))
    os.replace(b, aside)
    os.replace(a, b)
    os.replace(aside, a)


def check_out(out: Path, store: Store, overwrite: bool) -> None:
    """Refuse an output folder whose replacing could lose anything but an earlier release."""
    if out.exists() and not out.is_dir():
        raise BuildError(f"{out} is a file, not a folder")
    if isinstance(store, LocalStore) and store.root.is_relative_to(out):
        raise BuildError(f"{out} holds the store {store.root}: choose another --out")
    archive = out.with_name(out.name + ".zip")
    if archive.exists() and not is_release_zip(archive):
        raise BuildError(f"{archive} is in the way: a rebuild replaces or deletes the archive "
                         "of the release beside it, and this is not one; move it")
    if not out.is_dir() or not any(out.iterdir()):
        return
    if not overwrite:
        raise BuildError(f"{out} exists and is not empty (use --overwrite to replace a release)")
    if not is_release(out):
        raise BuildError(f"{out} is not a conedata release (no manifest.json of ours in it), so "
                         "--overwrite leaves it alone: choose a new or empty folder")


def is_release(folder: Path) -> bool:
    """Whether `folder` holds a release this tool built (its manifest names the tool)."""
    try:
        with open(folder / "manifest.json", "rb") as f:
            head = f.read(1 << 16)  # the manifest of a big release is tens of MB; the head says
    except OSError:
        return False
    return b'\n  "tool": "conedata ' in head


def is_release_zip(path: Path) -> bool:
    """Whether `path` is an archive of a release this tool built (`--archive zip`)."""
    try:
        with zipfile.ZipFile(path) as zf, zf.open("manifest.json") as f:
            return b'\n  "tool": "conedata ' in f.read(1 << 16)
    except (OSError, KeyError, zipfile.BadZipFile):
        return False


def remove_tree(root: Path, threads: int = 8) -> None:
    """Delete a folder like `shutil.rmtree` (symlinks are removed, never followed), unlinking
    each folder's files on threads: where the disk is mounted with `discard`, as here, an
    unlink waits for the device, so a large release takes seconds to delete serially."""
    if os.path.islink(root):
        os.unlink(root)  # the link, never what it points to
        return
    with ThreadPoolExecutor(threads) as pool:
        for folder, dirs, files in os.walk(root, topdown=False):
            links = [d for d in dirs if os.path.islink(os.path.join(folder, d))]
            names = [os.path.join(folder, n) for n in files + links]
            for i in range(0, len(names), 4096):  # a folder at a time, in bounded batches
                list(pool.map(os.unlink, names[i:i + 4096], chunksize=256))
            os.rmdir(folder)


