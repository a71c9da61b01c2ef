"""The claim queue: hand each unlabelled crop to one labeler at a time, over any number of
processes sharing one store.

The store is the only source of truth. A claim is the conditional create of
`claims/<name>.json` (`If-None-Match: *`); an expired claim is taken over with `If-Match` on the
ETag we read, so of two processes racing for one crop exactly one wins. What this module keeps in
memory is only a cache that makes claiming cheap: the `cone_img/` listing, read lazily page by
page behind a cursor (never the whole store per request), the names known to be annotated (merged
from an equally lazy `annotations/` listing), and claims known to be held by others until they
expire. A stale cache costs an extra request, never a double claim.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import random
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from typing import Any

from conedata.schema import annotation_key
from conedata.storage import NotFound, PreconditionFailed, Store, StoreError

IMG_PREFIX = "cone_img/"
CLAIM_PREFIX = "claims/"
ANN_PREFIX = "annotations/"
META_PREFIX = "crops/"
META_REFRESH_SECONDS = 300.0
_END = "\U0010ffff"  # after every key: the listing is exhausted
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp", ".bmp")
# Look for crops added behind the cursor this often (a cheap listing after the last name).
REFRESH_SECONDS = 15.0
# A labeler's cached claims: how many to resume before handing out new ones.
MAX_HELD = 8
# Seconds the claim cleaner lets deletions gather into one request.
CLEAN_PAUSE = 0.2
# Served processes split each page of names into blocks of this many and shuffle the blocks.
BLOCK = 32
# No claiming ahead once fewer crops than this may be left: a spare held in one process while
# the labeler's next request lands in another would otherwise leave one of the last crops
# unclaimable until it expires, and hand that labeler a 204 with work still waiting.
AHEAD_MIN_LEFT = 1000
log = logging.getLogger("conedata.app")


def claim_key(name: str) -> str:
    return f"{CLAIM_PREFIX}{name}.json"


def iso(ts: float) -> str:
    return datetime.fromtimestamp(ts, UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


@dataclass(frozen=True)
class Claim:
    """A claim as stored in `claims/<name>.json`."""

    name: str
    labeler: str
    claimed_at: float
    expires: float
    etag: str | None = None
    # In this process's memory only: `next` has handed it to the labeler already, who may have
    # saved it since through another server process.
    handed: bool = field(default=False, compare=False)

    @property
    def image(self) -> str:
        return IMG_PREFIX + self.name

    def live(self, now: float | None = None) -> bool:
        return self.expires > (time.time() if now is None else now)

    def to_json(self) -> bytes:
        return json.dumps({
            "image": self.image, "labeler": self.labeler,
            "claimed_at": iso(self.claimed_at), "expires_at": iso(self.expires),
            "claimed_ts": self.claimed_at, "expires_ts": self.expires,
        }).encode()

    @classmethod
    def parse(cls, name: str, data: bytes, etag: str | None) -> Claim:
        try:
            d = json.loads(data)
            return cls(name, str(d["labeler"]), float(d["claimed_ts"]), float(d["expires_ts"]), etag)
        except (ValueError, KeyError, TypeError):
            # An unreadable claim protects nothing: treat it as long expired.
            return cls(name, "", 0.0, 0.0, etag)


class ClaimQueue:
    """Claims crops for labelers; one per process, shared by its threads."""

    def __init__(self, store: Store, ttl: float = 600.0, *, background_release: bool = False,
                 shuffle: bool = False, ahead: bool = False) -> None:
        self.store = store
        self.ttl = ttl
        # Served apps claim each labeler's next crop in the background as soon as one is handed
        # out, so `next` usually answers from memory. The spare is a real claim in the store
        # (exclusive, with the same expiry), only made earlier.
        self._ahead = ahead
        self._ahead_pool: ThreadPoolExecutor | None = None
        self._ahead_pid: int | None = None
        self._filling: dict[str, Future[None]] = {}
        # Served processes visit each page of names in their own random order, so two of them
        # rarely race for the same crop (a lost race costs two requests); tests keep the order.
        self._rng = random.Random() if shuffle else None
        self._last_listed: str | None = None
        # Served apps delete the claims of saved crops in a housekeeping thread: a saved crop is
        # never handed out again whether its claim file is gone yet or not, so the save need not
        # wait for that delete.
        self._background = background_release
        self._releases: queue.SimpleQueue[str] = queue.SimpleQueue()
        self._cleaner_pid: int | None = None
        self._pool: ThreadPoolExecutor | None = None
        self._pool_pid: int | None = None
        self._lock = threading.Lock()
        self._names: list[str] = []  # cone_img/ names read so far, sorted
        self._listing: Iterator[str] | None = None
        self._complete = False
        self._last_refresh = 0.0
        self._ann_iter: Iterator[str] | None = None
        self._ann_last = ""  # last annotations/ key merged into _done
        self._done: set[str] = set()
        self._meta_iter: Iterator[str] | None = None
        self._meta_last = ""
        self._meta: set[str] = set()  # names with crops/<name>.json (conedata crop)
        self._meta_real_last = ""
        self._meta_recheck = 0.0
        # name -> (expiry, holder) of a live claim that another process made
        self._held: dict[str, tuple[float, str]] = {}
        self._inflight: set[str] = set()
        self._mine: dict[str, dict[str, Claim]] = {}  # labeler -> name -> claim
        self._skipped: dict[str, set[str]] = {}
        self._pos = 0

    # --- the cached listing ---------------------------------------------------------------

    def _more_names(self, n: int = 32 * BLOCK) -> bool:
        """Read up to `n` more crop names behind the cursor; False when the listing is done."""
        if self._complete:
            return False
        if self._listing is None:
            last = IMG_PREFIX + self._last_listed if self._last_listed else None
            self._listing = self.store.list(IMG_PREFIX, start_after=last)
        page: list[str] = []
        for key in self._listing:
            name = key[len(IMG_PREFIX):]
            self._last_listed = name
            if "/" in name or not name.lower().endswith(IMAGE_SUFFIXES):
                continue
            page.append(name)
            if len(page) >= n:
                break
        else:
            self._listing = None
            self._complete = True
            self._last_refresh = time.monotonic()
        if self._rng is not None:
            # Visit the page's blocks in this process's own order, each block in name order:
            # two processes then mostly work in different blocks.
            blocks = [page[i:i + BLOCK] for i in range(0, len(page), BLOCK)]
            self._rng.shuffle(blocks)
            page = [name for block in blocks for name in block]
        self._names += page
        return bool(page)

    def warm(self) -> None:
        """Read the first page of names now, so the first labeler does not wait for it."""
        try:
            with self._lock:
                if not self._names:
                    self._more_names()
        except StoreError as e:
            log.warning("could not list the crops yet: %s", e)

    def _refresh(self) -> None:
        """After a complete pass, look for crops added after the last known name."""
        if self._complete and time.monotonic() - self._last_refresh > REFRESH_SECONDS:
            self._complete = False
            self._more_names()

    def _known_done(self, name: str) -> bool:
        """Merge the annotations/ listing up to `name` (both are sorted) and look it up."""
        target = annotation_key(name)
        while self._ann_last < target:
            if self._ann_iter is None:
                self._ann_iter = self.store.list(ANN_PREFIX, start_after=self._ann_last or None)
            key = next(self._ann_iter, None)
            if key is None:
                self._ann_iter = None
                self._ann_last = _END  # listing exhausted; the check after claiming covers the rest
                break
            self._ann_last = key
            if key.endswith(".json"):
                self._done.add(key[len(ANN_PREFIX):-5])
        return name in self._done

    def has_meta(self, name: str) -> bool:
        """Whether `crops/<name>.json` exists, from a lazily merged listing of `crops/`."""
        target = f"{META_PREFIX}{name}.json"
        with self._lock:
            if self._meta_last == _END and time.monotonic() > self._meta_recheck:
                self._meta_last = self._meta_real_last  # look for records made since
            while self._meta_last < target:
                if self._meta_iter is None:
                    self._meta_iter = self.store.list(META_PREFIX,
                                                      start_after=self._meta_last or None)
                key = next(self._meta_iter, None)
                if key is None:
                    self._meta_iter = None
                    self._meta_last = _END
                    self._meta_recheck = time.monotonic() + META_REFRESH_SECONDS
                    break
                self._meta_last = self._meta_real_last = key
                if key.endswith(".json"):
                    self._meta.add(key[len(META_PREFIX):-5])
            return name in self._meta

    def _candidates(self, labeler: str, exclude: set[str] | frozenset[str]) -> Iterator[str]:
        """Names worth trying, starting after the last one handed out, one full lap."""
        now = time.time()
        skipped = self._skipped.get(labeler, set())
        seen = 0
        while True:
            if self._pos >= len(self._names) and not self._more_names():
                if not self._names:
                    return
                self._pos = 0
            if self._complete and seen >= len(self._names):
                return
            name = self._names[self._pos]
            self._pos += 1
            seen += 1
            if name in self._inflight or name in skipped or IMG_PREFIX + name in exclude:
                continue
            held = self._held.get(name)
            if (held is not None and held[0] > now) or self._known_done(name):
                continue
            yield name

    # --- claiming -----------------------------------------------------------------------------

    def next(self, labeler: str, *, exclude: set[str] | frozenset[str] = frozenset(),
             prefetch: Callable[[str], Any] | None = None) -> Claim | None:
        """Claim the next unlabelled crop for `labeler`; None when nothing is left.

        A claim the labeler already holds (and has not got in `exclude`) is handed back first,
        so a reloaded page resumes where it was. `prefetch(name)` (reading the image, say) runs
        alongside the last check of a fresh claim, to save the caller a round trip.
        """
        claim = self._resume(labeler, exclude)
        if claim is None and self._ahead:
            with self._lock:
                filling = self._filling.get(labeler)
            if filling is not None:
                # The spare is on its way: waiting for it costs less than racing it.
                with contextlib.suppress(Exception):
                    filling.result(timeout=10)
                claim = self._resume(labeler, exclude)
        if claim is None:
            with self._lock:
                self._refresh()
            claim = self._claim_new(labeler, exclude, prefetch)
        if claim is None:
            return None
        with self._lock:
            mine = self._mine.get(labeler, {})
            if claim.name in mine:
                mine[claim.name] = replace(claim, handed=True)
        if self._ahead:
            self._fill_later(labeler, exclude | {claim.image}, prefetch)
        return claim

    def _resume(self, labeler: str, exclude: set[str] | frozenset[str]) -> Claim | None:
        while True:
            now = time.time()
            with self._lock:
                claim = next((c for c in self._mine.get(labeler, {}).values()
                              if c.image not in exclude and c.expires > now + 30), None)
            # A spare not handed out yet was checked when it was claimed. One handed out before
            # may have been saved since through another process (each request of a labeler may
            # land on either): handing it back would only earn a 412.
            if claim is None or not claim.handed \
                    or self.store.etag(annotation_key(claim.name)) is None:
                return claim
            self._mark_done(claim.name)

    def _fill_later(self, labeler: str, exclude: set[str] | frozenset[str],
                    prefetch: Callable[[str], Any] | None) -> None:
        """Claim a spare crop for `labeler` in the background unless one is held or coming."""
        now = time.time()
        with self._lock:
            if labeler in self._filling:
                return
            if self._complete and len(self._names) - len(self._done) < AHEAD_MIN_LEFT:
                return
            mine = self._mine.get(labeler, {})
            if any(c.image not in exclude and c.expires > now + 30 for c in mine.values()):
                return
            if self._ahead_pool is None or self._ahead_pid != os.getpid():
                self._ahead_pool = ThreadPoolExecutor(16, thread_name_prefix="conedata-ahead")
                self._ahead_pid = os.getpid()
                self._filling = {}
            taken = frozenset(exclude) | {c.image for c in mine.values()}
            fut = self._ahead_pool.submit(self._fill, labeler, taken, prefetch)
            self._filling[labeler] = fut

    def _fill(self, labeler: str, exclude: frozenset[str],
              prefetch: Callable[[str], Any] | None) -> None:
        try:
            self._claim_new(labeler, exclude, prefetch)
        except Exception as e:  # a spare is only a head start; next() claims one itself
            log.warning("could not claim ahead for %s: %s", labeler, e)
        finally:
            with self._lock:
                self._filling.pop(labeler, None)

    def _claim_new(self, labeler: str, exclude: set[str] | frozenset[str],
                   prefetch: Callable[[str], Any] | None) -> Claim | None:
        while True:
            with self._lock:
                name = next(self._candidates(labeler, exclude), None)
                if name is None:
                    return None
                self._inflight.add(name)
                at = self._pos - 1
            try:
                claim = self._try_claim(name, labeler, prefetch)
            finally:
                with self._lock:
                    self._inflight.discard(name)
            if claim is None and self._rng is not None:
                # Taken or saved by someone else: another process is likely working through
                # this block. Leave it to them (the next lap comes back to it).
                with self._lock:
                    if self._pos > at:
                        self._pos = max(self._pos, (at // BLOCK + 1) * BLOCK)
            if claim is not None:
                with self._lock:
                    mine = self._mine.setdefault(labeler, {})
                    mine[name] = claim
                    if len(mine) > MAX_HELD:
                        mine.pop(next(iter(mine)))
                return claim

    def _try_claim(self, name: str, labeler: str,
                   prefetch: Callable[[str], Any] | None = None) -> Claim | None:
        # No look for an annotation first: the listing merged in _known_done covers those saved
        # before it, and the check after claiming covers the rest (one round trip fewer).
        store = self.store
        now = time.time()
        claim = Claim(name, labeler, now, now + self.ttl)
        try:
            etag = store.put(claim_key(name), claim.to_json(), if_none_match=True,
                              durable=False)
        except PreconditionFailed:
            try:
                data, old_etag = store.get(claim_key(name))
            except NotFound:
                return None  # released a moment ago; the next lap may get it
            old = Claim.parse(name, data, old_etag)
            if old.live(now):
                # Not even its own labeler takes over a live claim: it may be a spare that
                # another process keeps for them and would hand them too, one crop twice.
                with self._lock:
                    self._held[name] = (old.expires, old.labeler)
                return None
            try:
                etag = store.put(claim_key(name), claim.to_json(), if_match=old_etag,
                                 durable=False)
            except PreconditionFailed:
                return None  # someone else took it over first
        # A save by someone whose claim we replaced may have landed in between.
        pending = self._executor().submit(prefetch, name) if prefetch else None
        saved_meanwhile = store.etag(annotation_key(name)) is not None
        if pending is not None:
            with contextlib.suppress(Exception):  # the caller reads it again and reports it
                pending.result()
        if saved_meanwhile:
            self._mark_done(name)
            self._delete_quietly(name, etag)
            return None
        return Claim(name, labeler, claim.claimed_at, claim.expires, etag)

    def _executor(self) -> ThreadPoolExecutor:
        with self._lock:
            if self._pool is None or self._pool_pid != os.getpid():
                self._pool = ThreadPoolExecutor(8, thread_name_prefix="conedata-prefetch")
                self._pool_pid = os.getpid()
            return self._pool

    def _mark_done(self, name: str) -> None:
        with self._lock:
            self._done.add(name)
            self._held.pop(name, None)
            for mine in self._mine.values():
                mine.pop(name, None)

    def _delete_quietly(self, name: str, etag: str | None) -> None:
        with contextlib.suppress(NotFound, PreconditionFailed):
            self.store.delete(claim_key(name), if_match=etag)

    # --- reading, renewing, releasing ----------------------------------------------------------

    def held(self, name: str, labeler: str) -> Claim | None:
        """`labeler`'s claim on `name` if this process made it and it is still live.

        Nobody can take over a live claim, so this needs no request to the store.
        """
        with self._lock:
            claim = self._mine.get(labeler, {}).get(name)
        return claim if claim is not None and claim.live() else None

    def current(self, name: str) -> Claim | None:
        """The claim stored for `name` (live or not), None if there is none."""
        try:
            data, etag = self.store.get(claim_key(name))
        except NotFound:
            return None
        return Claim.parse(name, data, etag)

    def renew(self, name: str, labeler: str) -> Claim | None:
        """Extend the labeler's own claim (or claim it if free); None if someone else holds it."""
        old = self.current(name)
        now = time.time()
        if old is not None and old.live(now) and old.labeler != labeler:
            return None
        claim = Claim(name, labeler, old.claimed_at if old and old.labeler == labeler else now,
                      now + self.ttl)
        try:
            if old is None:
                etag = self.store.put(claim_key(name), claim.to_json(), if_none_match=True,
                                      durable=False)
            else:
                etag = self.store.put(claim_key(name), claim.to_json(), if_match=old.etag,
                                      durable=False)
        except PreconditionFailed:
            return None
        claim = Claim(name, labeler, claim.claimed_at, claim.expires, etag, handed=True)
        with self._lock:
            self._mine.setdefault(labeler, {})[name] = claim
        return claim

    def release(self, name: str, claim: Claim, *, skipped: bool = False) -> None:
        """Delete `claim` (only if unchanged since read)."""
        self._delete_quietly(name, claim.etag)
        with self._lock:
            self._mine.get(claim.labeler, {}).pop(name, None)
            if skipped:
                self._skipped.setdefault(claim.labeler, set()).add(name)

    def saved(self, name: str, claim: Claim | None = None) -> None:
        """The crop now has an annotation: never hand it out again; drop `claim` (ours)."""
        self._mark_done(name)
        if claim is None:
            return
        if not self._background:
            self._delete_quietly(name, claim.etag)
            return
        with self._lock:
            if self._cleaner_pid != os.getpid():  # first use in this (forked) process
                self._cleaner_pid = os.getpid()
                threading.Thread(target=self._clean, name="conedata-claims", daemon=True).start()
        self._releases.put(name)

    def _clean(self) -> None:
        # Whatever queued up meanwhile goes in one request (S3 DeleteObjects): a busy server
        # made one DELETE per saved crop. A saved crop's claim is dropped whoever holds it now:
        # nobody can save it again, and a claimer that took it over checks for the annotation.
        while True:
            names = [self._releases.get()]
            time.sleep(CLEAN_PAUSE)
            with contextlib.suppress(queue.Empty):
                while len(names) < 1000:
                    names.append(self._releases.get_nowait())
            try:
                self.store.delete_many([claim_key(n) for n in names])
            except StoreError as e:
                log.warning("could not delete the claims of %d saved crops (%s, ...): %s",
                            len(names), names[0], e)

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {"listed": len(self._names), "complete": self._complete,
                    "known_done": len(self._done)}
