"""Time spent per crop, buffered per process and written in batches under `stats/`.

A save already costs two durable writes (claim, annotation); a third per crop for a statistic
would cost as much again. So each process collects records in memory and writes them every few
seconds as one `stats/<host>-<pid>-<start>-<seq>.jsonl` object (never rewritten). A crash loses at
most those seconds of timing figures, never an annotation.
"""

from __future__ import annotations

import atexit
import json
import logging
import os
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

from conedata.bounded_json import load_json
from conedata.layout import STATS as PREFIX
from conedata.storage import NotFound, Store, StoreError

from .refreshed import Refreshed

FLUSH_SECONDS = 3.0
log = logging.getLogger("conedata.app")


class StatsLog:
    """Buffered per-crop records: {"image", "labeler", "seconds", "status", "saved_at"}."""

    def __init__(self, store: Store, flush_seconds: float = FLUSH_SECONDS, *,
                 flush_at_exit: bool = False) -> None:
        self.store = store
        self.flush_seconds = flush_seconds
        self._lock = threading.Lock()
        self._buf: list[dict[str, Any]] = []
        self._seq = 0
        self._last = time.monotonic()
        self._stem = f"{socket.gethostname()}-{os.getpid()}-{int(time.time())}"
        # Served processes write batches from a short-lived thread, not in the save request
        # that happens to come by (a PUT round trip on S3 added to that save).
        self._background = flush_at_exit
        if flush_at_exit:
            atexit.register(self.flush)

    def record(self, image: str, labeler: str, seconds: float, status: str) -> None:
        """Buffer one record; every few seconds the request that comes by writes the batch."""
        with self._lock:
            self._buf.append({"image": image, "labeler": labeler, "seconds": seconds,
                              "status": status, "saved_at": time.time()})
            due = time.monotonic() - self._last > self.flush_seconds or len(self._buf) >= 500
            if due:
                self._last = time.monotonic()  # one flush per period, however many saves see it
        if due and self._background:
            threading.Thread(target=self.flush, name="conedata-stats", daemon=True).start()
        elif due:
            self.flush()

    def flush(self) -> None:
        """Write the buffered records as one object now."""
        with self._lock:
            self._last = time.monotonic()
            batch, self._buf = self._buf, []
            self._seq += 1
            key = f"{PREFIX}{self._stem}-{self._seq:06d}.jsonl"
        if not batch:
            return
        data = "".join(json.dumps(r) + "\n" for r in batch).encode()
        try:
            self.store.put(key, data, if_none_match=True)
        except StoreError as e:
            log.warning("could not write %d timing records: %s", len(batch), e)
            with self._lock:
                self._buf[:0] = batch  # try again next time


def read_batch(store: Store, key: str) -> Iterator[tuple[str, str, float]]:
    """(crop name, labeler, seconds) of one stats object; nothing if it is unreadable."""
    try:
        data, _ = store.get(key)
    except NotFound:
        return
    for line in data.decode(errors="replace").splitlines():
        try:
            r = load_json(line)
            yield str(r["image"]).rsplit("/", 1)[-1], str(r["labeler"]), float(r["seconds"])
        except (ValueError, KeyError, TypeError):
            continue


class AgreementCache:
    """`conedata.agreement`'s report and per-crop disagreements of the store, each recomputed
    every AGREEMENT_SECONDS in the background (app.refreshed) while requests get the last one."""

    def __init__(self, store: Store) -> None:
        from conedata import agreement  # numpy and the metrics, only once a page asks

        self._report = Refreshed(lambda: agreement.report(store), AGREEMENT_SECONDS,
                                 "agreement report")
        self._apart = Refreshed(lambda: agreement.disagreements(store), AGREEMENT_SECONDS,
                                "disagreements")

    def get(self) -> dict[str, Any]:
        return self._report.get()

    def disagreements(self) -> dict[str, dict[str, float]]:
        """Per crop, how far apart its two labelings (`overlap`) or label and prediction
        (`model`) are, as fresh as `get`."""
        return self._apart.get()


# It reads every gold and twice-labelled crop: fresh enough for a page that refreshes itself.
AGREEMENT_SECONDS = 30.0
