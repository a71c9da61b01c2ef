"""The claim cap: one labeler holds at most `MAX_LIVE` live claims over every process that shares
the store, not per process.

Each process knows its own claims; the others' are files under `claims/`. After each new claim the
queue counts the labeler's live claims: its own as they are, the others' from a listing of
`claims/` at most `FRESH_SECONDS` old, and from a listing made then and there once the count comes
within one of the cap. A listing reads only the claims this process has not seen yet (nobody takes
over a live claim, so its holder stays until it expires or goes) and none of a crop it knows saved.
Counting after claiming, not before, is what makes the cap hold when two processes claim for one
labeler at the same moment: each sees the other's claim, and the one over the cap gives its claim
back. Only a count over the cap reads the counted claims again (a claim of a saved crop, or one
released elsewhere, does not count) before it refuses.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol

from conedata.layout import CLAIMS, annotation_key
from conedata.storage import Store

from .claim import read_claim

# How old the listing of `claims/` a count uses may be, while the count is not near the cap.
FRESH_SECONDS = 1.0
# Live claims one labeler may hold: the crop on screen, the page's two preloaded ones (label.js
# AHEAD), the server's spare and one whose save is still on its way. More is a labeler hoarding
# crops. A spare is only claimed while one more claim would stay within the cap, so a spare never
# makes the labeler's own next request a refusal.
MAX_LIVE = 5


class TooManyClaims(Exception):
    """The labeler holds `MAX_LIVE` live claims already: save or skip one first."""

    def __init__(self, labeler: str) -> None:
        super().__init__(f"{labeler} holds {MAX_LIVE} crops already: save or skip one first")


class CapTarget(Protocol):
    """What the cap needs of the claim queue (app.claims.protocol.ClaimQueue)."""

    def known_claims(self) -> dict[str, tuple[float, str]]: ...
    def mine(self, labeler: str) -> set[str]: ...
    def saved_here(self, name: str) -> bool: ...
    def mark_done(self, name: str) -> None: ...
    def let_go(self, labeler: str, name: str) -> None: ...


class ClaimCap:
    """Counts a labeler's live claims in the store, for the queue of one process."""

    def __init__(self, store: Store, target: CapTarget) -> None:
        self.store = store
        self.target = target
        # name -> (expiry, holder) of the live claims the last count read. Kept apart from what
        # the queue knows, so the sweep still reads (and cleans up) every claim it is not sure of.
        self._seen: dict[str, tuple[float, str]] = {}
        self._listed_at = float("-inf")  # time.monotonic() when that listing was done
        self._list_began = float("-inf")  # ...and when it began
        self._lock = threading.Lock()
        self._listing = threading.Lock()

    def live(self, labeler: str, limit: int | None = None) -> list[str]:
        """The names `labeler` holds a live claim on: this process's own claims as they are now,
        the others' from a listing at most `FRESH_SECONDS` old, listed again when the count comes
        within one of `limit` (a claim of a crop saved through another process still counts)."""
        asked = time.monotonic()
        with self._lock:
            fresh = asked - self._listed_at < FRESH_SECONDS
        names = self._count(labeler, None if fresh else asked)
        if fresh and limit is not None and len(names) >= limit - 1:
            names = self._count(labeler, asked)
        return names

    def _count(self, labeler: str, listed_since: float | None) -> list[str]:
        """The count from the last listing, or from one begun after `listed_since`."""
        now = time.time()
        known = self.target.known_claims()
        here = {n for n in self.target.mine(labeler) if known.get(n, (0.0, ""))[0] > now}
        seen = self._seen
        if listed_since is not None:
            # One listing at a time: one begun after `listed_since` saw every claim made before,
            # so the threads that waited for it share it instead of each listing again.
            with self._listing:
                if self._list_began <= listed_since:
                    self._list_began = time.monotonic()
                    self._list(known, now)
                seen = self._seen
        return sorted(here | {n for n, (exp, who) in seen.items() if who == labeler and exp > now})

    def _list(self, known: dict[str, tuple[float, str]], now: float) -> None:
        """Every live claim under `claims/` (name -> (expiry, holder)) into `_seen`."""
        with self._lock:
            known = {**self._seen, **known}
        seen: dict[str, tuple[float, str]] = {}
        unseen = []
        for key in self.store.list(CLAIMS):
            if not key.endswith(".json"):
                continue
            name = key[len(CLAIMS):-5]
            if self.target.saved_here(name):
                continue  # its claim is deleted soon, and counts for nothing meanwhile
            got = known.get(name)
            if got is None or got[0] <= now:
                unseen.append(name)
            else:
                seen[name] = got
        # Claims made elsewhere since the last listing, read side by side: a count waits for all.
        with ThreadPoolExecutor(8) as pool:
            for claim in pool.map(lambda n: read_claim(self.store, n), unseen):
                if claim is not None and claim.live(now):  # else released since the listing
                    seen[claim.name] = claim.expires, claim.labeler
        with self._lock:
            self._seen, self._listed_at = seen, time.monotonic()

    def refuse_if_full_here(self, labeler: str) -> None:
        """Raise TooManyClaims if `labeler` holds MAX_LIVE live claims made in this process, as
        checked in the store (some may be gone through another process): no claim is tried then."""
        now = time.time()
        known = self.target.known_claims()
        here = [n for n in self.target.mine(labeler) if known.get(n, (0.0, ""))[0] > now]
        if len(here) >= MAX_LIVE and self.verified(labeler, here) >= MAX_LIVE:
            raise TooManyClaims(labeler)

    def over(self, labeler: str, limit: int) -> bool:
        """Whether `labeler` holds more than `limit` live claims on unsaved crops."""
        names = self.live(labeler, limit)
        return len(names) > limit and self.verified(labeler, names) > limit

    def verified(self, labeler: str, names: Iterable[str]) -> int:
        """How many of `names` `labeler` really holds a live claim on, their crop unsaved; the
        queue forgets the rest."""
        mine = self.target.mine(labeler)
        count = 0
        for name in names:
            stored = read_claim(self.store, name)
            if stored is None or stored.labeler != labeler or not stored.live():
                with self._lock:
                    self._seen.pop(name, None)
                if name in mine:
                    self.target.let_go(labeler, name)
            elif self.store.etag(annotation_key(name)) is not None:
                self.target.mark_done(name)
            else:
                count += 1
        return count
