"""The crops a labeler gets before the plain queue, and where their saves of them go.

The plain queue (app.claims) hands out crops without an annotation. These have one, so they are
found here and claimed like any crop (an exclusive claim file: two labelers never hold one):

- crops a reviewer returned: to their own labeler first, to anyone after `return_grace` seconds;
- gold crops, every `1 / gold_rate`-th crop a labeler gets, unannounced (it looks like any crop);
  the save goes to `gold-answers/`, never over the gold label;
- overlap crops (`overlap` > 0, conedata.overlap): labelled by someone else and not yet twice,
  handed without the first label; the save goes to `second/`.

A save of a handed-out crop is a first save (`If-None-Match: *`) to the label page, which does not
know what kind of crop it had; `route` sends it to the right place, in whichever process it lands.

Finding these crops means listing the store (the annotation index, `gold/`). A request never waits
for that once a process has a first answer: a stale answer is refreshed in the background and the
request uses the last one, so a crop returned through another process reaches its labeler one
scan later.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from conedata import gold, layout, overlap
from conedata.layout import annotation_key, image_key
from conedata.saving import Precondition, Saved
from conedata.schema import Annotation, SchemaError, parse_annotation
from conedata.storage import NotFound, Store, StoreError

from .claims import Claim, ClaimQueue
from .index import AnnotationIndex, Record

# How often a process looks through its index (which lists the store at most every few seconds)
# and lists the gold crops.
SCAN_SECONDS = 2.0
GOLD_SCAN_SECONDS = 30.0
DEFAULT_RETURN_GRACE = 3600.0
DEFAULT_GOLD_RATE = 0.05
log = logging.getLogger("conedata.app")
T = TypeVar("T")


@dataclass(frozen=True)
class Task:
    """A claimed crop with what the label page shows of it besides the pixels."""

    claim: Claim
    extra: dict[str, Any]


class Refreshed(Generic[T]):
    """A value recomputed every `seconds`: by the first caller, then in one background thread
    at a time while callers get the last value."""

    def __init__(self, compute: Callable[[], T], seconds: float, name: str) -> None:
        self.compute = compute
        self.seconds = seconds
        self.name = name
        self._lock = threading.Lock()
        self._value: T | None = None
        self._at = 0.0
        self._running = False

    def get(self) -> T:
        with self._lock:
            value = self._value
            if value is not None:
                if not self._running and time.monotonic() - self._at >= self.seconds:
                    self._running = True
                    threading.Thread(target=self._refresh, name=f"conedata-{self.name}",
                                     daemon=True).start()
                return value
        value = self.compute()  # nothing to answer from yet
        with self._lock:
            if self._value is None:
                self._value, self._at = value, time.monotonic()
            return self._value

    def change(self, edit: Callable[[T], T]) -> None:
        """Apply a change made in this process to the value held (no-op before the first)."""
        with self._lock:
            if self._value is not None:
                self._value = edit(self._value)

    def _refresh(self) -> None:
        try:
            value = self.compute()
        except StoreError as e:  # the last value stays; the next request tries again
            log.warning("could not refresh the %s: %s", self.name, e)
            with self._lock:
                self._running = False
            return
        with self._lock:
            self._value, self._at, self._running = value, time.monotonic(), False


Scan = tuple[list[Record], list[Record]]


class Tasks:
    """One per process, shared by its threads."""

    def __init__(self, queue: ClaimQueue, index: AnnotationIndex, *,
                 return_grace: float = DEFAULT_RETURN_GRACE, overlap: float = 0.0,
                 gold_rate: float = DEFAULT_GOLD_RATE) -> None:
        self.queue = queue
        self.store: Store = queue.store
        self.index = index
        self.return_grace = return_grace
        self.overlap = overlap
        self.gold_every = round(1 / gold_rate) if gold_rate > 0 else 0
        self._lock = threading.Lock()
        self._scans = Refreshed(self._scan_now, SCAN_SECONDS, "task-scan")
        self._gold = Refreshed(lambda: set(gold.gold_names(self.store)), GOLD_SCAN_SECONDS,
                               "gold-list")
        self._seconds: set[str] = set()  # overlap crops known to have their second labeling
        self._handed: dict[str, int] = {}

    # --- what the index and the store say -----------------------------------------------------

    def _scan(self) -> Scan:
        """(returned crops, overlap crops waiting for their second labeling), as last scanned."""
        return self._scans.get()

    def _scan_now(self) -> Scan:
        returned, twice = [], []
        for r in self.index.records():
            a = r.annotation
            if a is None:
                continue
            if a.review is not None and a.review.state == "returned":
                returned.append(r)
            elif (self.overlap > 0 and a.status == "labeled" and r.name not in self._seconds
                  and overlap.in_overlap(r.name, self.overlap)):
                twice.append(r)
        return returned, twice

    def gold_names(self) -> set[str]:
        return self._gold.get()

    def forget(self, name: str) -> None:
        """`name` was saved: do not offer it as returned until the next scan says so."""
        self._scans.change(lambda scan: ([r for r in scan[0] if r.name != name], scan[1]))

    def _current(self, name: str) -> tuple[Annotation | None, str | None]:
        try:
            data, etag = self.store.get(annotation_key(name))
            return parse_annotation(data), etag
        except (NotFound, SchemaError):
            return None, None

    def _claim(self, name: str, labeler: str) -> Claim | None:
        return self.queue.renew(name, labeler)

    # --- handing out ----------------------------------------------------------------------

    def next(self, labeler: str, exclude: Iterable[str]) -> Task | None:
        """A returned, gold or overlap crop for `labeler`, claimed; None: use the plain queue."""
        skip = set(exclude)
        task = self.returned(labeler, skip)
        if task is None and self.gold_every:
            with self._lock:
                count = self._handed[labeler] = self._handed.get(labeler, 0) + 1
            if count % self.gold_every == 0:
                task = self._gold_task(labeler, skip)
        if task is None and self.overlap > 0:
            task = self._overlap_task(labeler, skip)
        return task

    def returned(self, labeler: str, skip: set[str]) -> Task | None:
        """Claim a returned crop for `labeler`: one of theirs, else one that waited too long."""
        now = time.time()
        records = self._scan()[0]
        mine = [r for r in records if r.annotation and r.annotation.labeler == labeler]
        others = [r for r in records if r.annotation and r.annotation.labeler != labeler
                  and r.annotation.review and now - r.annotation.review.at.timestamp()
                  > self.return_grace]
        for rec in mine + others:
            if image_key(rec.name) in skip or (claim := self._claim(rec.name, labeler)) is None:
                continue
            # The index may be a few seconds behind another process: the file says for sure.
            ann, etag = self._current(rec.name)
            if ann is None or ann.review is None or ann.review.state != "returned":
                self.forget(rec.name)
                self.queue.release(rec.name, claim)
                continue
            return Task(claim, {"etag": etag, "annotation": ann.model_dump(mode="json"),
                                "returned": ann.review.model_dump(mode="json")})
        return None

    def _gold_task(self, labeler: str, skip: set[str]) -> Task | None:
        for name in sorted(self.gold_names()):
            if image_key(name) in skip or self.store.etag(layout.gold_answer_key(name, labeler)):
                continue
            ann, _ = self._current(name)
            if ann is None or ann.labeler == labeler:
                continue  # not labelled yet (the plain queue hands it out) or labelled by them
            if (claim := self._claim(name, labeler)) is not None:
                return Task(claim, {})
        return None

    def _overlap_task(self, labeler: str, skip: set[str]) -> Task | None:
        for rec in self._scan()[1]:
            a = rec.annotation
            if image_key(rec.name) in skip or a is None or a.labeler == labeler:
                continue
            if self.store.etag(layout.second_key(rec.name)) is not None:
                with self._lock:
                    self._seconds.add(rec.name)
                continue
            if (claim := self._claim(rec.name, labeler)) is not None:
                return Task(claim, {})
        return None

    # --- saving ------------------------------------------------------------------------------

    def route(self, name: str, body: Mapping[str, Any], labeler: str,
              precondition: Precondition, size: tuple[int, int]) -> Saved | None:
        """Save a first save of a gold or overlap crop where it belongs; None: an ordinary save."""
        if not precondition.create:
            return None
        is_gold = name in self.gold_names()
        if not is_gold and not overlap.in_overlap(name, self.overlap):
            return None
        ann, _ = self._current(name)
        if ann is None or ann.labeler == labeler:
            return None  # the crop's own first labeling (or a 412 for its labeler, as before)
        if is_gold:
            return gold.record_answer(self.store, name, body, labeler=labeler, size=size)
        saved = overlap.record_second(self.store, name, body, labeler=labeler, size=size)
        with self._lock:
            self._seconds.add(name)
        return saved
