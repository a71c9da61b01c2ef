"""What runs behind the claim queue in a served process: deleting the claims of saved crops
(`ClaimCleaner`) and sweeping `claims/` for leftovers and expired claims (`ClaimSweeper`).

A saved crop is never handed out again whether its claim file is gone yet or not, and a claim
stops counting at its holder's save (`Claim.ended_by`), so a save need not wait for that delete;
whatever queues up meanwhile goes in one request (S3 DeleteObjects) instead of one DELETE per
saved crop.

A crop with an annotation is not always done: returned, gold and overlap crops have one and are
labelled again under a claim like any other (app.tasks). Housekeeping deletes only claims that
are over: expired, or ended by their holder's own save; a live claim on such a crop stays until
it expires or its holder saves or releases it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import random
import threading
import time
from dataclasses import dataclass, field
from typing import Protocol

from conedata.layout import CLAIMS, annotation_key, claim_key
from conedata.storage import NotFound, PreconditionFailed, Store, StoreError

from .claim import Claim, ending_save, stored_annotation

# Seconds the cleaner lets deletions gather into one request.
CLEAN_PAUSE = 0.2
# The sweep deletes a claim ended by its holder's save only once the save is this old: until
# then the saving process's cleaner deletes it (unconditionally, in a batch), and must not find
# in its place a claim someone took since.
LEFTOVER_SECONDS = 60.0
log = logging.getLogger("conedata.app")


class ClaimCleaner:
    """Deletes the claims of saved crops in batches, in a daemon thread of each process."""

    def __init__(self, store: Store) -> None:
        self.store = store
        self._names: queue.SimpleQueue[str] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._pid: int | None = None

    def saved(self, name: str) -> None:
        """`name`'s claim was ended by its holder's save (in this process): delete it soon.
        Nobody else can hold it meanwhile: it is live until deleted."""
        with self._lock:
            if self._pid != os.getpid():  # first use in this (forked) process
                self._pid = os.getpid()
                threading.Thread(target=self._run, name="conedata-claims", daemon=True).start()
        self._names.put(name)

    def _run(self) -> None:
        while True:
            names = [self._names.get()]
            time.sleep(CLEAN_PAUSE)
            with contextlib.suppress(queue.Empty):
                while len(names) < 1000:
                    names.append(self._names.get_nowait())
            try:
                self.store.delete_many([claim_key(n) for n in names])
            except StoreError as e:
                log.warning("could not delete the claims of %d saved crops (%s, ...): %s",
                            len(names), names[0], e)


# How often each served process looks through `claims/` (jittered, so processes take turns).
SWEEP_SECONDS = 10.0


class SweepTarget(Protocol):
    """What the sweep needs of the claim queue (app.claims.protocol.ClaimQueue)."""

    def sweep_view(self) -> tuple[set[str], set[str], dict[str, float]]: ...
    def note_held(self, name: str, expires: float, labeler: str) -> None: ...
    def offer(self, name: str) -> None: ...
    def mark_done(self, name: str) -> None: ...
    def lost(self, name: str) -> None: ...


@dataclass
class Swept:
    """What one sweep did, for the log and the tests."""

    claims: int = 0
    saved: list[str] = field(default_factory=list)     # claims ended by a save, deleted
    expired: list[str] = field(default_factory=list)   # expired claims, deleted and offered
    gone: list[str] = field(default_factory=list)      # known held, released elsewhere: offered
    lost: list[str] = field(default_factory=list)      # ours, released elsewhere: offered


class ClaimSweeper:
    """Looks through `claims/`: deletes claims ended by their holder's save (left by a process
    that died before its cleaner ran) and expired ones, and tells the queue which crops are free
    again. A live claim on a crop with an older annotation (a returned, gold or overlap crop)
    stays.

    Deletes are conditional on the ETag read, so a claim taken over meanwhile stays; any number
    of processes may sweep at once.
    """

    def __init__(self, store: Store, target: SweepTarget) -> None:
        self.store = store
        self.target = target
        self._lock = threading.Lock()
        self._pid: int | None = None

    def start(self) -> None:
        with self._lock:
            if self._pid == os.getpid():
                return
            self._pid = os.getpid()
        threading.Thread(target=self._run, name="conedata-sweep", daemon=True).start()

    def _run(self) -> None:
        rng = random.Random()
        while True:
            time.sleep(SWEEP_SECONDS * rng.uniform(0.5, 1.5))
            try:
                got = self.sweep()
            except StoreError as e:
                log.warning("could not sweep the claims: %s", e)
                continue
            if got.saved or got.expired:
                log.info("claims sweep: %d of saved crops and %d expired deleted",
                         len(got.saved), len(got.expired))

    def sweep(self, now: float | None = None) -> Swept:
        """One pass over `claims/`."""
        now = time.time() if now is None else now
        # Read before listing: every claim of ours named here was written before the listing.
        mine, done, held = self.target.sweep_view()
        got = Swept()
        listed: set[str] = set()
        for key in self.store.list(CLAIMS):
            if not key.endswith(".json"):
                continue
            name = key[len(CLAIMS):-5]
            listed.add(name)
            got.claims += 1
            if name in mine or held.get(name, 0.0) > now:
                continue  # ours, or known live: nothing to learn until it expires
            try:
                data, etag = self.store.get(key)
            except NotFound:
                continue
            claim = Claim.parse(name, data, etag)
            annotated, ann = stored_annotation(self.store, name)
            if annotated:
                self.target.mark_done(name)  # never the plain queue's to hand out again
                if not claim.live(now):
                    if self._delete(key, etag):
                        got.expired.append(name)
                elif (ending := ending_save(self.store, claim, ann)) is not None:
                    # The saving process's cleaner deletes it, unless that process died.
                    saved_at = ending.updated_at.timestamp() if ending.updated_at else now
                    if now - saved_at > LEFTOVER_SECONDS and self._delete(key, etag):
                        got.saved.append(name)
                else:  # its holder labels it again (app.tasks): it stays theirs
                    self.target.note_held(name, claim.expires, claim.labeler)
            elif claim.live(now):
                self.target.note_held(name, claim.expires, claim.labeler)
            elif self._delete(key, etag):
                got.expired.append(name)
                self.target.offer(name)
        for name, expires in held.items():
            if expires > now and name not in listed and name not in done:
                got.gone.append(name)
                self.target.offer(name)
        for name in mine - listed - done:
            if self.store.etag(annotation_key(name)) is not None:
                self.target.mark_done(name)  # saved through another process
            else:
                got.lost.append(name)
                self.target.lost(name)
        return got

    def _delete(self, key: str, etag: str | None) -> bool:
        try:
            self.store.delete(key, if_match=etag)
        except (NotFound, PreconditionFailed):
            return False
        return True
