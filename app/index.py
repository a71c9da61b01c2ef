"""A per-process, periodically refreshed index of the annotations, for review and progress.

Review and progress need every annotation; reading them all per request would not scale, so this
cache lists `annotations/` at most every few seconds and reads only files it has not seen (or whose
listed ETag changed). Saves made through this process update it at once.

A process starting cold would still read every annotation once (100,000 GETs on S3: minutes
before its first review page). So processes share a snapshot, `index/annotations.jsonl.gz`: per
annotation its ETag, parsed fields and geometry warnings, plus the timing records of the `stats/`
batches read so far. A cold process loads it (one GET), lists as always and reads only files whose
listed ETag differs from the snapshot's or that it does not hold. The listing stays the truth: a
stale snapshot costs reads, never a wrong answer; a broken one is ignored with a warning.
"""

from __future__ import annotations

import gzip
import logging
import statistics
import threading
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError, field_validator, model_validator

from conedata import __version__
from conedata.layout import ANNOTATIONS as ANN_PREFIX
from conedata.layout import IMAGES, annotation_key, annotation_name, crop_name
from conedata.layout import INDEX_SNAPSHOT as SNAPSHOT_KEY
from conedata.layout import STATS as STATS_PREFIX
from conedata.schema import KEYPOINT_NAMES, Annotation, Prelabel, SchemaError, parse_annotation
from conedata.storage import NotFound, Store, StoreError, check_key, md5_etag

from .geom import warnings_for
from .stats import read_batch

MAX_AGE = 5.0
SNAPSHOT_FORMAT = "conedata-annotation-index"
# Bump when a line's meaning changes: a process ignores a snapshot of any other version.
SNAPSHOT_VERSION = 1
# A refresh that had to read this many files (or this many changes seen since the last snapshot:
# reads plus this process's saves) writes a new snapshot, so the next cold process need not.
SNAPSHOT_AFTER = 1000
# Several workers each see every change; at most one snapshot per worker per this many seconds
# keeps a busy day from turning into a stream of multi-megabyte PUTs.
SNAPSHOT_MIN_INTERVAL = 300.0
log = logging.getLogger("conedata.app")


@dataclass
class Record:
    """What review and progress need to know about one annotation."""

    name: str
    etag: str | None
    annotation: Annotation | None
    error: str | None = None
    warnings: list[dict[str, Any]] = field(default_factory=list)
    # The listing's version of the file when it was read: bookkeeping, not part of the record.
    listed: str | None = field(default=None, compare=False)


class SnapshotHead(BaseModel):
    """The snapshot's first line: what wrote it and how many annotation lines follow."""

    format: str
    version: int
    tool: str
    annotations: int
    written_at: float | None = None

    @model_validator(mode="after")
    def _ours(self) -> SnapshotHead:
        if self.format != SNAPSHOT_FORMAT or self.version != SNAPSHOT_VERSION:
            raise ValueError(f"format {self.format!r} version {self.version!r}, this version "
                             f"reads {SNAPSHOT_FORMAT!r} version {SNAPSHOT_VERSION}")
        if self.tool != __version__:
            # Warnings are computed by the geometry rules of the version that wrote them.
            raise ValueError(f"written by conedata {self.tool!r}, this is {__version__}")
        return self


class SnapshotLine(BaseModel):
    """One annotation: its ETag and, validated only when used, its fields; or why it is broken."""

    name: str
    etag: str
    ann: dict[str, Any] | None
    error: str | None
    warnings: list[dict[str, Any]]

    @field_validator("name")
    @classmethod
    def _a_crop(cls, name: str) -> str:
        if crop_name(name) != name:
            raise ValueError(f"names an impossible annotation: {name!r}")
        check_key(annotation_key(name))  # InvalidKey is a ValueError
        return name

    @field_validator("etag")
    @classmethod
    def _an_etag(cls, etag: str) -> str:
        if not etag:
            raise ValueError("a line without an ETag")
        return etag

    @model_validator(mode="after")
    def _ann_or_error(self) -> SnapshotLine:
        if self.ann is None and self.error is None:
            raise ValueError("neither the annotation nor why it could not be read")
        return self


class SnapshotTail(BaseModel):
    """The last line: the stats batches read, and the seconds per crop they held."""

    batches: list[str]
    seconds: list[tuple[str, str, float]]


@dataclass
class Snapshot:
    """A loaded snapshot: annotation lines by name (their fields validated when used), and the
    timings."""

    lines: dict[str, SnapshotLine]
    batches: set[str]
    seconds: list[tuple[str, str, float]]

    def record(self, name: str, etag: str | None) -> Record | None:
        """The snapshot's record of `name` if it is of exactly that ETag, else None."""
        line = self.lines.get(name)
        if line is None or etag is None or line.etag != etag:
            return None
        try:
            ann = None if line.ann is None else Annotation.model_validate(line.ann)
        except ValidationError:
            return None  # fields a newer schema would reject: read the file instead
        return Record(name, etag, ann, line.error, line.warnings)


class BadSnapshot(ValueError):
    """A snapshot this version cannot trust (corrupt, truncated, another format version)."""


_M = TypeVar("_M", bound=BaseModel)


def _line(model: type[_M], text: bytes, number: int) -> _M:
    """Line `number` of the snapshot as `model`, or BadSnapshot naming what is wrong in it."""
    try:
        return model.model_validate_json(text)
    except ValidationError as e:
        err = e.errors(include_url=False)[0]
        field = "".join(f" {p}" for p in err["loc"][:1]) + "".join(f".{p}" for p in err["loc"][1:])
        raise BadSnapshot(f"line {number}{field}: {err['msg']}") from None


def parse_snapshot(data: bytes) -> Snapshot:
    """Check and decode snapshot bytes; BadSnapshot says why they cannot be used."""
    try:
        text = gzip.decompress(data)
    except (OSError, EOFError, zlib.error) as e:  # not gzip, truncated, bad CRC
        raise BadSnapshot(f"not a whole gzip file: {e}") from None
    rows = text.splitlines()
    if len(rows) < 2:
        raise BadSnapshot("no header and tail")
    head = _line(SnapshotHead, rows[0], 1)
    if head.annotations != len(rows) - 2:
        raise BadSnapshot(f"{len(rows) - 2} annotation lines, header says {head.annotations}")
    tail = _line(SnapshotTail, rows[-1], len(rows))
    lines = {}
    for number, row in enumerate(rows[1:-1], 2):
        line = _line(SnapshotLine, row, number)
        lines[line.name] = line
    return Snapshot(lines, set(tail.batches), tail.seconds)


def snapshot_bytes(records: list[Record], batches: list[str],
                   seconds: list[tuple[str, str, float]]) -> bytes:
    """The snapshot of these records and timings: gzip JSON lines, header first, timings last."""
    out = [SnapshotHead(format=SNAPSHOT_FORMAT, version=SNAPSHOT_VERSION, tool=__version__,
                        written_at=time.time(), annotations=len(records)).model_dump_json()]
    for r in records:
        out.append(SnapshotLine.model_construct(
            name=r.name, etag=r.etag,
            ann=r.annotation.model_dump(mode="json") if r.annotation is not None else None,
            error=r.error, warnings=r.warnings).model_dump_json())
    out.append(SnapshotTail(batches=batches, seconds=seconds).model_dump_json())
    # Level 5: within a few percent of 9's size at a fraction of its CPU, in a served process.
    return gzip.compress("\n".join(out).encode() + b"\n", compresslevel=5, mtime=0)


class AnnotationIndex:
    """Annotations and time-per-crop records by crop name."""

    def __init__(self, store: Store, max_age: float = MAX_AGE, *,
                 snapshot_after: int = SNAPSHOT_AFTER,
                 snapshot_interval: float = SNAPSHOT_MIN_INTERVAL) -> None:
        self.store = store
        self.max_age = max_age
        self.snapshot_after = snapshot_after
        self.snapshot_interval = snapshot_interval
        self._lock = threading.Lock()
        self._refreshing = threading.Lock()
        self._records: dict[str, Record] = {}
        self._seconds: dict[str, tuple[str, float]] = {}  # name -> (labeler, seconds)
        self._stamp = 0.0
        self._total: tuple[int, float] | None = None
        self._batches: set[str] = set()
        self._loaded = False  # the snapshot is read by the first refresh only
        self._etags_listed = False  # whether the listing reports ETags (S3 does, a folder not)
        self._changes = 0  # files read and saves made since the last snapshot was started
        self._written_at: float | None = None  # monotonic time of the last snapshot started
        self._writer: threading.Thread | None = None
        self._version = 0  # bumped by every change of the records (current's sorted copy)
        self._sorted: tuple[int, list[Record]] | None = None

    def _read(self, name: str, listed: str | None) -> Record:
        try:
            data, etag = self.store.get(annotation_key(name))
        except NotFound:
            return Record(name, None, None, "deleted")
        try:
            ann = parse_annotation(data)
        except SchemaError as e:
            return Record(name, etag, None, "; ".join(e.messages), listed=listed)
        return Record(name, etag, ann, None, warnings_for(ann), listed=listed)

    def _load_snapshot(self) -> Snapshot | None:
        """The shared snapshot, or None (missing, unreadable or untrusted: logged, never raised)."""
        try:
            data, _ = self.store.get(SNAPSHOT_KEY)
        except NotFound:
            return None
        except StoreError as e:
            log.warning("could not read the index snapshot %s: %s", SNAPSHOT_KEY, e)
            return None
        try:
            return parse_snapshot(data)
        except BadSnapshot as e:
            log.warning("ignoring the index snapshot %s: %s", SNAPSHOT_KEY, e)
            return None

    def refresh(self, *, force: bool = False) -> None:
        """List the store and read what changed, if the last refresh is older than `max_age`.

        One refresh at a time (a caller that waited for another finds the index fresh). The store
        is listed and read without holding the lock that saves (`update`) and readers take, and a
        record saved in the meantime is not overwritten by what the listing saw before it.
        """
        with self._refreshing:
            with self._lock:
                if not force and time.monotonic() - self._stamp < self.max_age:
                    return
                seen = dict(self._records)
            listed = {n: e for e in self.store.entries(ANN_PREFIX)
                      if (n := annotation_name(e.key)) is not None}
            batches = [k for k in self.store.list(STATS_PREFIX)
                       if k.endswith(".jsonl") and k not in self._batches]
            # Without ETags in the listing (a folder) a snapshot's record could only be checked
            # by reading the file, which is all a cold start costs there anyway.
            self._etags_listed = all(e.etag is not None for e in listed.values())
            snap = None
            if not self._loaded and self._etags_listed:
                snap = self._load_snapshot()
            self._loaded = True
            found: list[Record] = []
            todo = []
            for n, e in listed.items():
                have, v = seen.get(n), e.version
                # A save through this process left a record without the folder's stamp: read
                # once more, which records it.
                if have is not None and (v is None or v in (have.etag, have.listed)):
                    continue
                rec = snap.record(n, e.etag) if snap is not None else None
                if rec is not None:
                    found.append(rec)
                else:
                    todo.append((n, v))
            timings: list[tuple[str, str, float]] = []
            # Timings come merged, so only a snapshot whose batches all still exist is used.
            snap_batches: set[str] = set()
            if snap is not None and snap.batches <= set(batches):
                snap_batches = snap.batches
                timings += snap.seconds
                batches = [k for k in batches if k not in snap_batches]
            with ThreadPoolExecutor(16) as pool:
                found += pool.map(lambda nt: self._read(*nt), todo)
                for rows in pool.map(lambda k: list(read_batch(self.store, k)), batches):
                    timings += rows
            with self._lock:
                self._version += 1
                for rec in found:
                    if self._records.get(rec.name) is seen.get(rec.name):
                        self._records[rec.name] = rec
                for gone in set(seen) - set(listed):
                    if self._records.get(gone) is seen[gone]:
                        del self._records[gone]
                for name, who, seconds in timings:
                    self._seconds[name] = (who, seconds)
                self._batches |= snap_batches | set(batches)
                self._stamp = time.monotonic()
                self._changes += len(todo) + len(batches)
                self._maybe_snapshot()

    def _maybe_snapshot(self) -> None:
        """Start writing a snapshot in the background if enough changed (lock held)."""
        now = time.monotonic()
        if not self._etags_listed or self._changes < self.snapshot_after or (
                self._writer is not None and self._writer.is_alive()) or (
                self._written_at is not None and now - self._written_at < self.snapshot_interval):
            return
        self._written_at = now
        # Never in the request that came by: serialising 100,000 records takes a second or two.
        self._writer = threading.Thread(target=self.write_snapshot, name="conedata-index",
                                        daemon=True)
        self._writer.start()

    def write_snapshot(self) -> bool:
        """Write the snapshot of what this index holds now; False (and a warning) if it failed."""
        with self._lock:
            records = sorted((r for r in self._records.values() if r.etag), key=lambda r: r.name)
            batches = sorted(self._batches)
            seconds = [(n, w, s) for n, (w, s) in self._seconds.items()]
            changes, self._changes = self._changes, 0
        data = snapshot_bytes(records, batches, seconds)
        try:
            # A PUT replaces the whole object on both stores, so writers racing leave one whole
            # snapshot; whichever is older only costs the next cold process a few more reads.
            self.store.put(SNAPSHOT_KEY, data, durable=False)
        except StoreError as e:
            log.warning("could not write the index snapshot %s: %s", SNAPSHOT_KEY, e)
            with self._lock:
                self._changes += changes  # still due: tried again after the interval
            return False
        log.info("wrote the index snapshot %s: %d annotations, %d bytes (md5 %s)",
                 SNAPSHOT_KEY, len(records), len(data), md5_etag(data))
        return True

    def wait_snapshot(self, timeout: float | None = None) -> None:
        """Wait for a snapshot being written in the background (tests, benchmarks, shutdown)."""
        writer = self._writer
        if writer is not None:
            writer.join(timeout)

    def total_images(self) -> int:
        """How many crops `cone_img/` holds (listed at most every 30 s)."""
        with self._lock:
            if self._total is None or time.monotonic() - self._total[1] > 30:
                n = sum(1 for _ in self.store.list(IMAGES))
                self._total = (n, time.monotonic())
            return self._total[0]

    def update(self, name: str, ann: Annotation, etag: str, seconds: float | None,
               warnings: list[dict[str, Any]]) -> None:
        """Record a save made by this process."""
        with self._lock:
            self._version += 1
            self._records[name] = Record(name, etag, ann, None, warnings)
            self._changes += 1
            if seconds is not None and ann.labeler:
                self._seconds[name] = (ann.labeler, seconds)

    def records(self) -> list[Record]:
        self.refresh()
        with self._lock:
            return sorted(self._records.values(), key=lambda r: r.name)

    def current(self) -> list[Record]:
        """The records by name as held now, refreshed in the background when stale: a request
        waits for a listing only before the first one (the review list; on S3 a listing of
        20,000 annotations takes seconds)."""
        with self._lock:
            first = self._stamp == 0.0
            stale = time.monotonic() - self._stamp >= self.max_age
        if first:
            self.refresh()
        elif stale and not self._refreshing.locked():
            threading.Thread(target=self._refresh_quietly, name="conedata-index-refresh",
                             daemon=True).start()
        with self._lock:
            if self._sorted is None or self._sorted[0] != self._version:
                self._sorted = (self._version, sorted(self._records.values(),
                                                      key=lambda r: r.name))
            return self._sorted[1]

    def _refresh_quietly(self) -> None:
        try:
            self.refresh()
        except StoreError as e:  # the records held stay; the next request tries again
            log.warning("could not refresh the annotation index: %s", e)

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
            p = per.setdefault(who, {"labeler": who, "labeled": 0, "rejected": 0, "_s": [],
                                     "_pre": []})
            if a.prelabel is not None:
                p["_pre"].append(a.prelabel)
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
            p["prelabels"] = prelabel_figures(p.pop("_pre"))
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
            "prelabels": prelabel_figures([r.annotation.prelabel for r in recs if r.annotation
                                           is not None and r.annotation.prelabel is not None]),
        }


def prelabel_figures(prelabels: list[Prelabel]) -> dict[str, Any]:
    """Labels that started from a model's draft: accepted as is, corrected, and the mean
    correction per keypoint in crop px (the model's real error on real labels)."""
    per_point: list[list[float]] = [[] for _ in KEYPOINT_NAMES]
    for p in prelabels:
        for i, c in enumerate(p.corrections_px):
            if c is not None:
                per_point[i].append(c)
    return {
        "as_is": sum(p.accepted == "as_is" for p in prelabels),
        "corrected": sum(p.accepted == "corrected" for p in prelabels),
        "mean_correction_px": {name: round(statistics.fmean(v), 3) if v else None
                               for name, v in zip(KEYPOINT_NAMES, per_point, strict=True)},
    }
