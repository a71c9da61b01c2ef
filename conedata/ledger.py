"""A store's names, joined and remembered on disk (SQLite), so a build's memory does not grow
with the store: the listing of images, annotations and crop records, the image digests seen
(duplicates), the split groups met and the problems found. `conedata.filters` says what the
names and problems mean; this module knows only the problems a listing shows.
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import NamedTuple

from conedata import layout
from conedata.storage import Store

# IF NOT EXISTS: a ledger file another process filled opens as it is.
_SCHEMA = """
CREATE TABLE IF NOT EXISTS image (name TEXT PRIMARY KEY, size INTEGER) WITHOUT ROWID;  -- NULL: not listed
CREATE TABLE IF NOT EXISTS annotation (name TEXT PRIMARY KEY, stem TEXT NOT NULL) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS annotation_stem ON annotation (stem, name);
CREATE TABLE IF NOT EXISTS meta (name TEXT PRIMARY KEY) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS digest (digest BLOB PRIMARY KEY, name TEXT NOT NULL) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS split_group (split TEXT, name TEXT, PRIMARY KEY (split, name)) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS problem (seq INTEGER PRIMARY KEY, key TEXT, reason TEXT, message TEXT);
"""

# Names compare as SQLite's BINARY collation does (memcmp of UTF-8), which is code point order:
# the order of Python's sorted() and of an S3 listing.
_ANNOTATED = """
SELECT a.name, i.name IS NOT NULL,
       CASE WHEN i.name IS NOT NULL THEN (
           SELECT min(b.name) FROM annotation b JOIN image j ON j.name = b.name
           WHERE b.stem = a.stem AND b.name < a.name) END,
       m.name IS NOT NULL
FROM annotation a LEFT JOIN image i ON i.name = a.name LEFT JOIN meta m ON m.name = a.name
ORDER BY a.name
"""


class Annotated(NamedTuple):  # a tuple: pickled to a build worker for every crop
    name: str  # annotations/<name>.json exists
    has_image: bool  # cone_img/<name> exists (its size comes with its read)
    collides_with: str | None  # the first annotated image with the same stem, if not this one
    has_meta: bool  # crops/<name>.json exists


def stem(name: str) -> str:
    """The name without its extension: two crops with one stem would share release names."""
    return name.rsplit(".", 1)[0]


class Ledger:
    """One SQLite database: a file (a build's, in a temporary folder) or ":memory:"."""

    def __init__(self, path: str | Path = ":memory:") -> None:
        self.db = sqlite3.connect(path, isolation_level=None)
        # A scratch file, deleted after the build: nothing to sync; the journal (in memory)
        # is only there for ROLLBACK.
        self.db.executescript("PRAGMA journal_mode = MEMORY; PRAGMA synchronous = OFF; "
                              "PRAGMA locking_mode = EXCLUSIVE;" + _SCHEMA)

    def close(self) -> None:
        self.db.close()

    def fill(self, store: Store, *, sizes: bool = True) -> None:
        """List cone_img/, annotations/ and crops/ of `store` into the ledger (no object is
        read), with the problems names alone show: stray files under annotations/, then each
        image without an annotation. Without `sizes`, images are listed by name only (a
        folder store would stat each file for its size, a large share of the listing)."""
        strays = []

        def annotated() -> Iterator[str]:
            for key in store.list(layout.ANNOTATIONS):
                name = layout.annotation_name(key)
                if name is None:
                    strays.append(("stray_file", key,
                                   f"not named {layout.annotation_key('<image>')}"))
                    continue
                yield name

        if sizes:
            self.add_images((layout.image_name(e.key), e.size)
                            for e in store.entries(layout.IMAGES))
        else:
            self.add_images((layout.image_name(key), None) for key in store.list(layout.IMAGES))
        self.add_annotations(annotated())
        self.add_meta(k[len(layout.CROPS):-len(layout.JSON)] for k in store.list(layout.CROPS)
                      if k.endswith(layout.JSON))
        self.add_problems(strays)
        self.add_problems(("unlabelled", layout.image_key(name), "no annotation")
                          for name in self.unlabelled())

    @contextlib.contextmanager
    def transaction(self) -> Iterator[None]:
        """One transaction for what runs inside (nested: the outer one): a commit per crop
        costs more than the crop's bookkeeping."""
        if self.db.in_transaction:
            yield
            return
        self.db.execute("BEGIN")
        try:
            yield
        except BaseException:
            self.db.execute("ROLLBACK")
            raise
        self.db.execute("COMMIT")

    def _insert(self, sql: str, rows: Iterable[tuple[object, ...]]) -> None:
        with self.transaction():
            self.db.executemany(sql, rows)  # rows may come from a store listing that fails

    def add_images(self, entries: Iterable[tuple[str, int | None]]) -> None:
        """(name, size in bytes, or None where the listing did not give it) of each image."""
        self._insert("INSERT OR REPLACE INTO image VALUES (?, ?)", entries)

    def add_annotations(self, names: Iterable[str]) -> None:
        self._insert("INSERT OR IGNORE INTO annotation VALUES (?, ?)",
                     ((n, stem(n)) for n in names))

    def add_meta(self, names: Iterable[str]) -> None:
        self._insert("INSERT OR IGNORE INTO meta VALUES (?)", ((n,) for n in names))

    def annotated(self) -> Iterator[Annotated]:
        """Every annotated name in order, with what the listing knows of it."""
        for name, image, other, meta in self.db.execute(_ANNOTATED):
            yield Annotated(name, bool(image), other, bool(meta))

    def count_annotated(self) -> int:
        return int(self.db.execute("SELECT count(*) FROM annotation").fetchone()[0])

    def unlabelled(self) -> Iterator[str]:
        """Image names without an annotation, in order."""
        for (name,) in self.db.execute(
                "SELECT name FROM image WHERE name NOT IN (SELECT name FROM annotation) "
                "ORDER BY name"):
            yield name

    def images(self) -> Iterator[tuple[str, int | None]]:
        yield from self.db.execute("SELECT name, size FROM image ORDER BY name")

    def metas(self) -> Iterator[str]:
        for (name,) in self.db.execute("SELECT name FROM meta ORDER BY name"):
            yield name

    def first_with(self, pairs: Sequence[tuple[bytes | str, str]]) -> list[str]:
        """For each (digest, name) in order, the first name seen with those image bytes: the
        name itself if they are new. One insert and one lookup per batch: a statement per crop
        weighed on the build's main process."""
        rows = [(d if isinstance(d, bytes) else d.encode(), n) for d, n in pairs]
        before = self.db.total_changes
        self.db.executemany("INSERT OR IGNORE INTO digest VALUES (?, ?)", rows)
        if self.db.total_changes - before == len(rows):
            return [n for _, n in rows]  # all bytes new (ignored rows are no changes): no lookup
        first: dict[bytes, str] = {}
        for i in range(0, len(rows), 500):  # under SQLite's limit of bound parameters
            keys = list({d: None for d, _ in rows[i:i + 500]})
            first.update(self.db.execute(
                f"SELECT digest, name FROM digest WHERE digest IN ({','.join('?' * len(keys))})",
                keys))
        return [first[d] for d, _ in rows]

    def add_groups(self, pairs: Iterable[tuple[str, str]]) -> None:
        """Note that these (split, group) pairs have crops in the release."""
        self._insert("INSERT OR IGNORE INTO split_group VALUES (?, ?)", pairs)

    def group_counts(self) -> dict[str, int]:
        return dict(self.db.execute("SELECT split, count(*) FROM split_group GROUP BY split"))

    def add_problems(self, rows: Iterable[tuple[str, str, str]]) -> None:
        """(reason, key, message) of each problem, in the order found."""
        self._insert("INSERT INTO problem (reason, key, message) VALUES (?, ?, ?)", rows)

    def problems(self) -> Iterator[tuple[str, str, str]]:
        """(reason, key, message) by key, then reason, then the order found (a stable sort)."""
        yield from self.db.execute(
            "SELECT reason, key, message FROM problem ORDER BY key, reason, seq")


def scratch_folder(near: str | os.PathLike[str]) -> Path:
    """A new folder for a build's ledger, beside its release `near` and so on its disk: /tmp
    may be memory (tmpfs). The caller deletes it."""
    near = Path(near).resolve()
    return Path(tempfile.mkdtemp(prefix=f".{near.name}.ledger-", dir=near.parent))
