"""Wrong-password throttling per user name and client address together, and per client address,
shared by all workers.

A stranger's guesses count against the name from the stranger's address only, so they cannot
lock its owner out of her own address; each try is taken (counted as a failure) in the same
transaction that checks the limits, before the password is checked, so concurrent guesses cannot
all pass the check before any is counted. A right password gives its try back.
"""

from __future__ import annotations

import contextlib
import logging
import sqlite3
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("conedata.app")

# Failures older than this are forgotten.
WINDOW = 15 * 60.0
# A name may be mistyped this often from one address before that name waits there; an address
# (one office behind one NAT, many names) somewhat more often before it waits for every name.
NAME_LIMIT = 5
ADDRESS_LIMIT = 20
# The first wait is short, so a real user who mistyped is back quickly; each further failure
# doubles it, so a guesser gets a few dozen tries an hour instead of thousands a minute.
FIRST_WAIT = 30.0
MAX_WAIT = WINDOW


class Throttled(Exception):
    """Too many wrong passwords lately; `seconds` until the next try is taken."""

    def __init__(self, what: str, seconds: float) -> None:
        self.what, self.seconds = what, max(1, int(seconds + 0.999))
        super().__init__(f"too many wrong passwords for this {what}; try again in "
                         f"{self.seconds} s")


class LoginThrottle:
    """Failed logins in a small SQLite file (beside the users file), so that every worker
    process counts the same failures; in memory if that file cannot be made."""

    def __init__(self, path: Path | None) -> None:
        self._lock = threading.Lock()
        self._db = self._open(path)

    @staticmethod
    def _open(path: Path | None) -> sqlite3.Connection:
        if path is not None:
            try:
                db = sqlite3.connect(path, timeout=5, isolation_level=None,
                                     check_same_thread=False)
                db.execute("PRAGMA journal_mode=WAL")
                db.execute("CREATE TABLE IF NOT EXISTS failures (key TEXT NOT NULL, at REAL NOT NULL)")
                db.execute("CREATE INDEX IF NOT EXISTS failures_key ON failures (key, at)")
                path.chmod(0o600)
                return db
            except (sqlite3.Error, OSError) as e:
                log.warning("cannot keep failed logins in %s (%s): each worker counts its own",
                            path, e)
        db = sqlite3.connect(":memory:", isolation_level=None, check_same_thread=False)
        db.execute("CREATE TABLE failures (key TEXT NOT NULL, at REAL NOT NULL)")
        return db

    @contextlib.contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def _wait(self, db: sqlite3.Connection, key: str, limit: int, now: float) -> float:
        n, last = db.execute("SELECT COUNT(*), MAX(at) FROM failures WHERE key = ? AND at > ?",
                             (key, now - WINDOW)).fetchone()
        if n < limit:
            return 0.0
        return max(0.0, last + min(FIRST_WAIT * 2 ** (n - limit), MAX_WAIT) - now)

    def take(self, name: str, address: str) -> Try:
        """Take a try for `name` from `address`: Throttled if either must wait; else the try is
        counted as a failure at once, until `succeeded` gives it back."""
        now = time.time()
        keys = (("name", _pair_key(name, address), NAME_LIMIT),
                ("address", f"a:{address}", ADDRESS_LIMIT))
        with self._tx() as db:
            for what, key, limit in keys:
                wait = self._wait(db, key, limit, now)
                if wait > 0:
                    raise Throttled(what, wait)
            rows = [db.execute("INSERT INTO failures VALUES (?, ?)", (key, now)).lastrowid
                    for _, key, _ in keys]
            db.execute("DELETE FROM failures WHERE at < ?", (now - WINDOW,))
        return Try(name, address, tuple(r for r in rows if r is not None))

    def succeeded(self, taken: Try) -> None:
        """A right password: its try is given back, and the name's failures from this address
        are cleared (not the address's, nor the name's from other addresses)."""
        with self._tx() as db:
            db.executemany("DELETE FROM failures WHERE rowid = ?", [(r,) for r in taken.rows])
            db.execute("DELETE FROM failures WHERE key = ?",
                       (_pair_key(taken.name, taken.address),))


@dataclass(frozen=True)
class Try:
    """A login try taken by `LoginThrottle.take`: the failure rows it counted."""

    name: str
    address: str
    rows: tuple[int, ...]


def _pair_key(name: str, address: str) -> str:
    # An address holds no "|", so the last one ends the name whatever name was sent.
    return f"na:{name}|{address}"
