"""The crops a labeler gets before the plain queue, and where their saves of them go.

The plain queue (app.claims) hands out crops without an annotation. These have one, so they are
found here and claimed like any crop (an exclusive claim file: two labelers never hold one):

- crops a reviewer returned: to their own labeler first, to anyone after `return_grace` seconds
  (whose save of it the save rules then take: conedata.labels.returns.open_to_anyone);
- gold crops, every `1 / gold_rate`-th crop a labeler gets, unannounced (it looks like any crop);
  the save goes to `gold-answers/`, never over the gold label;
- overlap crops (`overlap` > 0, conedata.labels.overlap): labelled by someone else and not yet twice,
  handed without the first label; the save goes to `second/`. A gold crop is never an overlap
  crop (gold wins): its saves go to `gold-answers/`, so a second labeling would never come and
  the crop would be handed out without end.

A save of a handed-out crop is a first save (`If-None-Match: *`) to the label page, which does not
know what kind of crop it had; `route` sends it to the right place, in whichever process it lands.

Finding these crops means listing the store: `returned/` (conedata.labels.returns, a marker per
returned crop, so the cost is that of the returned crops, not of every annotation), `gold/`, and
`second-due/` (conedata.labels.second_due, a marker per overlap crop awaiting its second
labeling). A store an older version wrote has annotations without their markers: the first
process to look marks them once in the background (reading every annotation) and records it in
`index/markers.json`, so no later process reads them all for it. A request never waits for a listing once its process has a first
answer: a stale answer is refreshed in the background and the request uses the last one, so a crop
returned through another process reaches its labeler a scan later.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from conedata import layout
from conedata.labels import Precondition, Returned, Saved, gold, overlap, returns, second_due
from conedata.layout import annotation_key, image_key
from conedata.pool import bounded_map
from conedata.schema import Annotation, SchemaError, parse_annotation
from conedata.storage import NotFound, Store, StoreError

from .claims import Claim, ClaimQueue
from .index import AnnotationIndex
from .refreshed import Refreshed
from .returned_history import find_legacy

# How often a process lists the returned crops, the overlap crops awaiting a second labeling
# and the gold crops (each a listing of its markers).
SCAN_SECONDS = 2.0
OVERLAP_SCAN_SECONDS = 30.0
GOLD_SCAN_SECONDS = 30.0
DEFAULT_RETURN_GRACE = 3600.0
DEFAULT_GOLD_RATE = 0.05
# A marker whose annotation is not returned is deleted only once it is this old: a younger one may
# belong to a review whose annotation write is still on its way.
STALE_MARKER_SECONDS = 300.0
log = logging.getLogger("conedata.app")


@dataclass(frozen=True)
class Handout:
    """A claimed crop with what the label page shows of it besides the pixels."""

    claim: Claim
    extra: dict[str, Any]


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
        self._returned = Refreshed(self._returned_now, SCAN_SECONDS, "returned crops")
        self._restored = False
        self._marking = threading.Lock()  # one marking of an older store at a time
        self._marked = False
        self._overlap = Refreshed(self._overlap_now, OVERLAP_SCAN_SECONDS, "overlap crops")
        self._gold = Refreshed(lambda: set(gold.gold_names(self.store)), GOLD_SCAN_SECONDS,
                               "gold crops")
        self._seconds: set[str] = set()  # overlap crops known to have their second labeling
        self._due: dict[str, second_due.Due | None] = {}  # markers read (they never change)
        self._handed: dict[str, int] = {}

    # --- what the index and the store say -----------------------------------------------------

    def _returned_now(self) -> list[Returned]:
        names = returns.listed(self.store)
        with self._lock:
            restore, self._restored = not self._restored, True
        if restore:
            # A process's first look also marks, in the background, the returned crops that
            # have no marker (returned by an older version, or edited by hand) in a store not
            # marked yet: that reads every annotation, which no request should wait for.
            threading.Thread(target=self._restore, name="conedata-restore",
                             daemon=True).start()
        got = bounded_map(lambda n: returns.read(self.store, n), sorted(names), 8)
        return [r for r in got if r is not None]

    def _restore(self) -> None:
        """Mark what an older version left unmarked, once per store (and per process at most)."""
        with self._marking:
            if not self._marked:
                self._marked = self._mark_store()

    def _mark_store(self) -> bool:
        """The one-time marking; whether it is done (or was already)."""
        try:
            done = returns.marked_before(self.store)
            if done is not None and _number(done.get("overlap")) >= self.overlap:
                return True  # this store's annotations were marked once already
            found = [(r.name, r.annotation) for r in self.index.records() if r.annotation]
            if count := returns.mark_unmarked(self.store, found, returns.listed(self.store)):
                log.info("marked %d returned crops that had no marker", count)
            if self.overlap > 0:
                finished = {n for k in self.store.list(layout.SECOND)
                            if (n := layout.json_name(layout.SECOND, k))} | self.gold_names()
                if marked := second_due.mark_unmarked(self.store, found, self.overlap,
                                                      second_due.listed(self.store), finished):
                    log.info("marked %d overlap crops awaiting a second labeling", len(marked))
            legacy = find_legacy(self.store, found)
            returns.record_marked(self.store, {
                "overlap": self.overlap, "at": time.time(),
                "returns": {n: r.model_dump(mode="json") for n, r in sorted(legacy.items())}})
            return True
        except StoreError as e:
            log.warning("could not look for crops without their markers: %s", e)
            with self._lock:
                self._restored = False  # the next scan tries again
            return False

    def _overlap_now(self) -> list[str]:
        # The first look in a store not marked yet waits for the marking (as it waited for the
        # index's first read before the markers): once per store, not per process.
        self._restore()
        names = second_due.listed(self.store)
        with self._lock:
            for gone in set(self._due) - names:
                del self._due[gone]
        return sorted(n for n in names if overlap.in_overlap(n, self.overlap))

    def _due_marker(self, name: str) -> second_due.Due | None:
        with self._lock:
            if name in self._due:
                return self._due[name]
        got = second_due.read(self.store, name)
        with self._lock:
            self._due[name] = got
        return got

    def _drop_due(self, name: str, due: second_due.Due, *, now: float) -> None:
        """The crop is not awaiting a second labeling: forget it, and delete its marker once it
        is old enough that no annotation write can still be on its way after it."""
        with self._lock:
            self._seconds.add(name)
        if now - due.at > STALE_MARKER_SECONDS:
            second_due.unmark(self.store, name, due.etag)

    def gold_names(self) -> set[str]:
        return self._gold.get()

    def forget(self, name: str) -> None:
        """`name` was saved: do not offer it as returned until the next scan says so."""
        self._returned.change(lambda rs: [r for r in rs if r.name != name])

    def _current(self, name: str) -> tuple[Annotation | None, str | None]:
        try:
            data, etag = self.store.get(annotation_key(name))
            return parse_annotation(data), etag
        except (NotFound, SchemaError):
            return None, None

    def _claim(self, name: str, labeler: str) -> Claim | None:
        return self.queue.renew(name, labeler)

    # --- handing out ----------------------------------------------------------------------

    def next(self, labeler: str, exclude: Iterable[str]) -> Handout | None:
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

    def returned(self, labeler: str, skip: set[str]) -> Handout | None:
        """Claim a returned crop for `labeler`: one of theirs, else one that waited too long."""
        now = time.time()
        marked = self._returned.get()
        mine = [r for r in marked if r.labeler == labeler]
        others = [r for r in marked if r.labeler != labeler and now - r.at > self.return_grace]
        for r in mine + others:
            if image_key(r.name) in skip or (claim := self._claim(r.name, labeler)) is None:
                continue
            # The marker is a hint, and the scan a few seconds old: the annotation says for sure.
            ann, etag = self._current(r.name)
            if ann is None or ann.review is None or ann.review.state != "returned":
                self.forget(r.name)
                self.queue.release(r.name, claim)
                if now - r.at > STALE_MARKER_SECONDS:
                    returns.unmark(self.store, r.name, r.etag)
                continue
            if ann.labeler != labeler and not returns.open_to_anyone(ann, self.return_grace, now):
                self.queue.release(r.name, claim)  # returned again since the marker: not yet
                continue
            return Handout(claim, {"etag": etag, "annotation": ann.model_dump(mode="json"),
                                "returned": ann.review.model_dump(mode="json")})
        return None

    def _gold_task(self, labeler: str, skip: set[str]) -> Handout | None:
        for name in sorted(self.gold_names()):
            if image_key(name) in skip or self.store.etag(layout.gold_answer_key(name, labeler)):
                continue
            ann, _ = self._current(name)
            if ann is None or ann.labeler == labeler:
                continue  # not labelled yet (the plain queue hands it out) or labelled by them
            if (claim := self._claim(name, labeler)) is not None:
                return Handout(claim, {})
        return None

    def _overlap_task(self, labeler: str, skip: set[str]) -> Handout | None:
        golden = self.gold_names()  # may be newer than the overlap scan
        for name in self._overlap.get():
            if image_key(name) in skip or name in golden or name in self._seconds:
                continue
            due = self._due_marker(name)
            if due is None or due.labeler == labeler:
                continue
            now = time.time()
            if self.store.etag(layout.second_key(name)) is not None:
                with self._lock:
                    self._seconds.add(name)
                second_due.unmark(self.store, name, due.etag)
                continue
            if (claim := self._claim(name, labeler)) is None:
                continue
            # The marker is a hint: the annotation says whether the crop awaits a second
            # labeling, and whose first labeling it is.
            ann, _ = self._current(name)
            if ann is None or ann.labeler == labeler or not second_due.awaiting(ann):
                self.queue.release(name, claim)
                if ann is None or ann.status != "labeled":
                    self._drop_due(name, due, now=now)  # a returned one is labelled again
                continue
            return Handout(claim, {})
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


def _number(value: object) -> float:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else -1.0
