"""A per-process, periodically refreshed index of the annotations, for review and progress.

Review and progress need every annotation; reading them all per request would not scale, so this
cache lists `annotations/` at most every few seconds and reads only files it has not seen (or whose
listed ETag changed). Saves made through this process update it at once.
"""

from __future__ import annotations

import statistics
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from conedata.schema import Annotation, SchemaError, parse_annotation
from conedata.storage import NotFound, Store

from .geom import warnings_for
from .stats import PREFIX as STATS_PREFIX
from .stats import read_batch

ANN_PREFIX = "annotations/"
MAX_AGE = 5.0


@dataclass
class Record:
    """What review and progress need to know about one annotation."""

    name: str
    etag: str | None
    annotation: Annotation | None
    error: str | None = None
    warnings: list[dict[str, Any]] = field(default_factory=list)


class AnnotationIndex:
    """Annotations and time-per-crop records by crop name."""

    def __init__(self, store: Store, max_age: float = MAX_AGE) -> None:
        self.store = store
        self.max_age = max_age
        self._lock = threading.Lock()
        self._records: dict[str, Record] = {}
        self._seconds: dict[str, tuple[str, float]] = {}  # name -> (labeler, seconds)
        self._stamp = 0.0
        self._total: tuple[int, float] | None = None
        self._batches: set[str] = set()

    def _read(self, name: str, etag: str | None) -> Record:
        try:
            data, etag = self.store.get(f"{ANN_PREFIX}{name}.json")
        except NotFound:
            return Record(name, None, None, "deleted")
        try:
            ann = parse_annotation(data)
        except SchemaError as e:
            return Record(name, etag, None, "; ".join(e.messages))
        return Record(name, etag, ann, None, warnings_for(ann))


    def refresh(self, *, force: bool = False) -> None:
        with self._lock:
            if not force and time.monotonic() - self._stamp < self.max_age:
                return
            listed = {e.key[len(ANN_PREFIX):-5]: e.etag for e in self.store.entries(ANN_PREFIX)
                      if e.key.endswith(".json")}
            todo = [(n, t) for n, t in listed.items()
                    if n not in self._records or (t is not None and self._records[n].etag != t)]
            batches = [k for k in self.store.list(STATS_PREFIX)
                       if k.endswith(".jsonl") and k not in self._batches]
            with ThreadPoolExecutor(16) as pool:
                for rec in pool.map(lambda nt: self._read(*nt), todo):
                    self._records[rec.name] = rec
                for key, rows in zip(batches, pool.map(
                        lambda k: list(read_batch(self.store, k)), batches), strict=True):
                    self._batches.add(key)
                    for name, who, seconds in rows:
                        self._seconds[name] = (who, seconds)
            for gone in set(self._records) - set(listed):
                del self._records[gone]
            self._stamp = time.monotonic()

    def total_images(self) -> int:
        """How many crops `cone_img/` holds (listed at most every 30 s)."""
        with self._lock:
            if self._total is None or time.monotonic() - self._total[1] > 30:
                n = sum(1 for _ in self.store.list("cone_img/"))
                self._total = (n, time.monotonic())
            return self._total[0]

    def update(self, name: str, ann: Annotation, etag: str, seconds: float | None,
               warnings: list[dict[str, Any]]) -> None:
        """Record a save made by this process."""
        with self._lock:
            self._records[name] = Record(name, etag, ann, None, warnings)
            if seconds is not None and ann.labeler:
                self._seconds[name] = (ann.labeler, seconds)

    def records(self) -> list[Record]:
        self.refresh()
        with self._lock:
            return sorted(self._records.values(), key=lambda r: r.name)

    def progress(self, total: int) -> dict[str, Any]:
        """Totals and per-labeler figures."""
        recs = self.records()
        with self._lock:
            seconds = dict(self._seconds)
        per: dict[str, dict[str, Any]] = {}
        labeled = rejected = invalid = warned = 0
        for r in recs:
            if r.annotation is None:
                invalid += 1
                continue
            a = r.annotation
            who = a.labeler or "(unknown)"
            p = per.setdefault(who, {"labeler": who, "labeled": 0, "rejected": 0, "_s": []})
            if a.status == "rejected":
                rejected += 1
                p["rejected"] += 1
            else:
                labeled += 1
                p["labeled"] += 1
            if r.warnings:
                warned += 1
        for _name, (who, s) in seconds.items():
            if who in per and 0 < s < 3600:
                per[who]["_s"].append(s)
        labelers = []
        for p in sorted(per.values(), key=lambda p: -(p["labeled"] + p["rejected"])):
            done = p["labeled"] + p["rejected"]
            times = p.pop("_s")
            p["total"] = done
            p["reject_rate"] = round(p["rejected"] / done, 4) if done else 0.0
            p["median_seconds"] = round(statistics.median(times), 2) if times else None
            labelers.append(p)
        done = labeled + rejected
        all_times = [s for _, s in seconds.values() if 0 < s < 3600]
        return {
            "total": total,
            "labeled": labeled,
            "rejected": rejected,
            "invalid": invalid,
            "with_warnings": warned,
            "remaining": max(total - done - invalid, 0),
            "reject_rate": round(rejected / done, 4) if done else 0.0,
            "median_seconds": round(statistics.median(all_times), 2) if all_times else None,
            "labelers": labelers,
        }
