"""The claim protocol: claim a crop for a labeler, resume it, claim one ahead, renew, release.

The store is the only source of truth. A claim is the conditional create of
`claims/<name>.json` (`If-None-Match: *`); an expired claim is taken over with `If-Match` on the
ETag we read, so of two processes racing for one crop exactly one wins. What this module keeps in
memory (the listing cursor, claims known to be held by others until they expire, this process's
own claims) only makes claiming cheap: a stale cache costs an extra request, never a double claim.

The cap on one labeler's live claims (`MAX_LIVE`) holds for every way of taking a claim: `next`,
a renewal that claims a crop afresh (PUT /api/claims/<image>) and the returned, gold and overlap
crops app.tasks claims through `renew`. It is per process: counting every process's claims from
`claims/` on each new claim would list `claims/` on most claims; so one labeler holds at most
MAX_LIVE claims per server process. One module over
~400 lines because claim, resume, claim ahead, renew and release share one lock and one cache.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from typing import Any

from conedata.labels import is_returned
from conedata.layout import IMAGES as IMG_PREFIX
from conedata.layout import annotation_key, claim_key
from conedata.storage import NotFound, PreconditionFailed, Store, StoreError

from .claim import Claim, ending_save, stored_annotation
from .housekeeping import ClaimCleaner, ClaimSweeper
from .listing import CropCursor

# A labeler's cached claims: how many to resume before handing out new ones.
MAX_HELD = 8
# Live claims one labeler may hold in one process: the crop on screen, the page's two preloaded
# ones (label/state.js AHEAD), the server's spare and one whose save is still on its way. More is a
# labeler hoarding crops.
MAX_LIVE = 5
# No claiming ahead once fewer crops than this may be left: a spare held in one process while
# the labeler's next request lands in another would otherwise leave one of the last crops
# unclaimable until it expires, and hand that labeler a 204 with work still waiting.
AHEAD_MIN_LEFT = 1000
log = logging.getLogger("conedata.app")

Names = set[str] | frozenset[str]
Prefetch = Callable[[str], Any] | None


class TooManyClaims(Exception):
    """The labeler holds `MAX_LIVE` live claims already: save or skip one first."""


class ClaimQueue:
    """Claims crops for labelers; one per process, shared by its threads."""

    def __init__(self, store: Store, ttl: float = 600.0, *, background_release: bool = False,
                 shuffle: bool = False, ahead: bool = False, order: str = "name") -> None:
        self.store = store
        self.ttl = ttl
        self.cursor = CropCursor(store, shuffle=shuffle and order == "name", order=order)
        # Served apps claim each labeler's next crop in the background as soon as one is handed
        # out, so `next` usually answers from memory. The spare is a real claim in the store
        # (exclusive, with the same expiry), only made earlier.
        self._ahead = ahead
        self._ahead_pool: ThreadPoolExecutor | None = None
        self._ahead_pid: int | None = None
        self._filling: dict[str, Future[None]] = {}
        # Served apps delete the claims of saved crops in a housekeeping thread.
        self._cleaner = ClaimCleaner(store) if background_release else None
        self._pool: ThreadPoolExecutor | None = None
        self._pool_pid: int | None = None
        self._lock = threading.Lock()
        # name -> (expiry, holder) of a live claim that another process made
        self._held: dict[str, tuple[float, str]] = {}
        self._inflight: set[str] = set()
        self._mine: dict[str, dict[str, Claim]] = {}  # labeler -> name -> claim
        self._skipped: dict[str, set[str]] = {}
        # Released here or found expired by the sweep: offered before the cursor's next name,
        # so a crop someone let go is free for everyone at once, not only on the next lap.
        self._freed: deque[str] = deque(maxlen=10_000)
        self._sweeper = ClaimSweeper(store, self) if background_release else None

    def warm(self) -> None:
        """Read the first page of names now, so the first labeler does not wait for it."""
        try:
            with self._lock:
                if not self.cursor.names:
                    self.cursor.more()
        except StoreError as e:
            log.warning("could not list the crops yet: %s", e)

    def has_meta(self, name: str) -> bool:
        """Whether `crops/<name>.json` exists, from a lazily merged listing of `crops/`."""
        return self.cursor.has_meta(name)

    def _candidates(self, labeler: str, exclude: Names) -> Iterator[str]:
        """Freed names first, then from the last one handed out on, one full lap."""
        now = time.time()
        skipped = self._skipped.get(labeler, set())
        mine = self._mine.get(labeler, {})  # resumed by _resume, or let go by this labeler
        for name in self._freed_names():
            if name in self.cursor.done.names:
                continue  # saved since: nobody's (kept, it would be walked on every claim)
            if name in skipped or name in mine or IMG_PREFIX + name in exclude \
                    or name in self._inflight:
                self._freed.append(name)  # someone else may want it
                continue
            yield name
        for name in self.cursor.lap():
            if name in self._inflight or name in skipped or name in mine \
                    or IMG_PREFIX + name in exclude:
                continue
            held = self._held.get(name)
            if (held is not None and held[0] > now) or self.cursor.known_done(name):
                continue
            yield name

    def _freed_names(self) -> Iterator[str]:
        for _ in range(len(self._freed)):
            if not self._freed:
                return
            yield self._freed.popleft()

    # --- claiming -----------------------------------------------------------------------------

    def next(self, labeler: str, *, exclude: Names = frozenset(),
             prefetch: Prefetch = None) -> Claim | None:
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
            self._check_cap(labeler)
            with self._lock:
                self.cursor.refresh()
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

    def _resume(self, labeler: str, exclude: Names) -> Claim | None:
        while True:
            now = time.time()
            with self._lock:
                claim = next((c for c in self._mine.get(labeler, {}).values()
                              if c.image not in exclude and c.expires > now + 30
                              and not c.task), None)
            # A spare not handed out yet was checked when it was claimed. One handed out before
            # may have been saved, skipped or released since through another process (each
            # request of a labeler may land on either): it is handed back only while its claim
            # file still names this labeler and the crop is unsaved.
            if claim is None or not claim.handed:
                return claim
            # Saved elsewhere is the common case (a save lands on either process): look first.
            annotated, ann = stored_annotation(self.store, claim.name)
            if annotated and ending_save(self.store, claim, ann) is not None:
                self._mark_done(claim.name)
                continue
            stored = self.current(claim.name)
            if stored is None or stored.labeler != labeler or not stored.live(now):
                self._let_go(labeler, claim.name)
                continue
            # Annotated before this claim: a gold or overlap crop (claimed by app.tasks) is
            # handed back as app.tasks hands it, bare; a returned one (or one the schema
            # refuses) needs the note app.tasks sends with it: it stays hers, and counts, but
            # is not resumed here.
            task = annotated and (ann is None or is_returned(ann))
            claim = replace(claim, etag=stored.etag, expires=stored.expires, task=task)
            with self._lock:
                if claim.name in self._mine.get(labeler, {}):
                    self._mine[labeler][claim.name] = claim
            if not task:
                return claim

    def _let_go(self, labeler: str, name: str) -> None:
        """`labeler` released (or lost) `name` elsewhere: not theirs, and not again at once."""
        with self._lock:
            self._mine.get(labeler, {}).pop(name, None)
            self._skipped.setdefault(labeler, set()).add(name)

    def _live_count(self, labeler: str) -> int:
        now = time.time()
        with self._lock:
            return sum(c.live(now) for c in self._mine.get(labeler, {}).values())

    def _check_cap(self, labeler: str) -> None:
        """Raise TooManyClaims if `labeler` holds MAX_LIVE live claims, checked in the store."""
        if self._live_count(labeler) < MAX_LIVE:
            return
        # Some may be gone through another process (saved, released): look before refusing.
        with self._lock:
            claims = list(self._mine.get(labeler, {}).values())
        for c in claims:
            stored = self.current(c.name)
            if stored is None or stored.labeler != labeler or not stored.live():
                self._let_go(labeler, c.name)
            elif stored.ended_by(stored_annotation(self.store, c.name)[1]):
                self._mark_done(c.name)  # saved since (a returned crop's older save is not)
        if self._live_count(labeler) >= MAX_LIVE:
            raise TooManyClaims(f"{labeler} holds {MAX_LIVE} crops already: save or skip one "
                                "first")

    def _fill_later(self, labeler: str, exclude: Names, prefetch: Prefetch) -> None:
        """Claim a spare crop for `labeler` in the background unless one is held or coming."""
        now = time.time()
        with self._lock:
            if labeler in self._filling:
                return
            left = self.cursor.left()
            if left is not None and left < AHEAD_MIN_LEFT:
                return
            mine = self._mine.get(labeler, {})
            if any(c.image not in exclude and c.expires > now + 30 and not c.task
                   for c in mine.values()):
                return
            if sum(c.live(now) for c in mine.values()) >= MAX_LIVE:
                return
            if self._ahead_pool is None or self._ahead_pid != os.getpid():
                self._ahead_pool = ThreadPoolExecutor(16, thread_name_prefix="conedata-ahead")
                self._ahead_pid = os.getpid()
                self._filling = {}
            taken = frozenset(exclude) | {c.image for c in mine.values()}
            fut = self._ahead_pool.submit(self._fill, labeler, taken, prefetch)
            self._filling[labeler] = fut

    def _fill(self, labeler: str, exclude: frozenset[str], prefetch: Prefetch) -> None:
        try:
            self._claim_new(labeler, exclude, prefetch)
        except Exception as e:  # a spare is only a head start; next() claims one itself
            log.warning("could not claim ahead for %s: %s", labeler, e)
        finally:
            with self._lock:
                self._filling.pop(labeler, None)

    def _claim_new(self, labeler: str, exclude: Names, prefetch: Prefetch) -> Claim | None:
        while True:
            with self._lock:
                self.cursor.compact()
                name = next(self._candidates(labeler, exclude), None)
                if name is None:
                    return None
                self._inflight.add(name)
                at = self.cursor.pos - 1
            try:
                claim = self._try_claim(name, labeler, prefetch)
            finally:
                with self._lock:
                    self._inflight.discard(name)
            if claim is None and self.cursor.shuffled:
                # Taken or saved by someone else: another process is likely working through
                # this block. Leave it to them (the next lap comes back to it).
                with self._lock:
                    self.cursor.skip_block(at)
            if claim is not None:
                with self._lock:
                    mine = self._mine.setdefault(labeler, {})
                    mine[name] = claim
                    if len(mine) > MAX_HELD:
                        mine.pop(next(iter(mine)))
                return claim

    def _try_claim(self, name: str, labeler: str, prefetch: Prefetch = None) -> Claim | None:
        # No look for an annotation first: the listing merged by the cursor covers those saved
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
            self.cursor.mark_done(name)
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

    def for_save(self, name: str, labeler: str) -> Claim | None:
        """The claim a save of `name` by `labeler` is made under: theirs, else the one stored.

        Another labeler's live claim that their own save has ended (`ending_save`: the annotation,
        or her gold answer or second labeling, is hers and newer than the claim) is None: its
        file is deleted a moment after that save (the cleaner), but it stopped counting at the save.
        """
        claim = self.held(name, labeler) or self.current(name)
        if claim is None or claim.labeler == labeler or not claim.live():
            return claim
        if ending_save(self.store, claim, stored_annotation(self.store, name)[1]) is not None:
            return None
        return claim

    def current(self, name: str) -> Claim | None:
        """The claim stored for `name` (live or not), None if there is none."""
        try:
            data, etag = self.store.get(claim_key(name))
        except NotFound:
            return None
        return Claim.parse(name, data, etag)

    def renew(self, name: str, labeler: str) -> Claim | None:
        """Extend the labeler's own claim (or claim it if free); None if someone else holds it.

        Claiming it afresh (no live claim of theirs) is a new claim: TooManyClaims at the cap.
        """
        old = self.current(name)
        now = time.time()
        if old is not None and old.live(now) and old.labeler != labeler:
            return None
        if old is None or old.labeler != labeler or not old.live(now):
            self._check_cap(labeler)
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
        with self._lock:
            known = self._mine.get(labeler, {}).get(name)
            claim = Claim(name, labeler, claim.claimed_at, claim.expires, etag, handed=True,
                          task=known is not None and known.task)
            self._mine.setdefault(labeler, {})[name] = claim
        return claim

    def release(self, name: str, claim: Claim, *, skipped: bool = False) -> None:
        """Delete `claim` (only if unchanged since read); the crop is free for others at once.

        A skip keeps it from the same labeler: here, and in the process that handed it out,
        which finds the claim gone when it would resume it.
        """
        self._delete_quietly(name, claim.etag)
        with self._lock:
            self._mine.get(claim.labeler, {}).pop(name, None)
            self._held.pop(name, None)
            if skipped:
                self._skipped.setdefault(claim.labeler, set()).add(name)
            if name not in self.cursor.done.names:
                self._freed.append(name)

    # --- what the sweep asks and tells (app.claims.housekeeping) -------------------------------

    def start_housekeeping(self) -> None:
        """Start the periodic sweep of `claims/` in this process (served apps)."""
        if self._sweeper is not None:
            self._sweeper.start()

    def sweep_view(self) -> tuple[set[str], set[str], dict[str, float]]:
        """(names this process holds claims on, names known saved, others' claims -> expiry)."""
        with self._lock:
            mine = {n for claims in self._mine.values() for n in claims}
            return mine, set(self.cursor.done.names), {n: e for n, (e, _) in self._held.items()}

    def note_held(self, name: str, expires: float, labeler: str) -> None:
        with self._lock:
            self._held[name] = (expires, labeler)

    def offer(self, name: str) -> None:
        """`name`'s claim is gone (released elsewhere, or expired and deleted): offer it first."""
        with self._lock:
            self._held.pop(name, None)
            if name not in self.cursor.done.names and name not in self._freed:
                self._freed.append(name)

    def mark_done(self, name: str) -> None:
        self._mark_done(name)

    def lost(self, name: str) -> None:
        """Our claim on `name` was released through another process: free it here too."""
        with self._lock:
            holders = [who for who, claims in self._mine.items() if name in claims]
        for who in holders:
            self._let_go(who, name)
        self.offer(name)

    def saved(self, name: str, claim: Claim | None = None) -> None:
        """The crop now has an annotation: never hand it out again; drop `claim` (ours)."""
        self._mark_done(name)
        if claim is None:
            return
        if self._cleaner is None or not claim.live():
            # An expired claim may be taken over any moment: delete only this one, now (the
            # cleaner's batch delete is unconditional, safe for a live claim only).
            self._delete_quietly(name, claim.etag)
        else:
            self._cleaner.saved(name)

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {"listed": len(self.cursor.names), "complete": self.cursor.complete,
                    "known_done": len(self.cursor.done.names)}
