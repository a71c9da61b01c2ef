"""What runs behind the claim queue in a served process: deleting the claims of saved crops.

A saved crop is never handed out again whether its claim file is gone yet or not, so a save
need not wait for that delete; whatever queues up meanwhile goes in one request (S3
DeleteObjects) instead of one DELETE per saved crop.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import threading
import time

from conedata.layout import claim_key
from conedata.storage import Store, StoreError

# Seconds the cleaner lets deletions gather into one request.
CLEAN_PAUSE = 0.2
log = logging.getLogger("conedata.app")


class ClaimCleaner:
    """Deletes the claims of saved crops in batches, in a daemon thread of each process."""

    def __init__(self, store: Store) -> None:
        self.store = store
        self._names: queue.SimpleQueue[str] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._pid: int | None = None

    def saved(self, name: str) -> None:
        """`name` has an annotation now: delete its claim soon, whoever holds it."""
        with self._lock:
            if self._pid != os.getpid():  # first use in this (forked) process
                self._pid = os.getpid()
                threading.Thread(target=self._run, name="conedata-claims", daemon=True).start()
        self._names.put(name)

    def _run(self) -> None:
        # A saved crop's claim is dropped whoever holds it now: nobody can save it again, and a
        # claimer that took it over checks for the annotation.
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
