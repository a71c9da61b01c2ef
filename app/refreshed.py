"""A value that is slow to find (a listing of the store) and kept fresh without making a request
wait for it."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

from conedata.storage import StoreError

log = logging.getLogger("conedata.app")
T = TypeVar("T")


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
        value: T | None = None
        try:
            value = self.compute()
        except StoreError as e:  # the last value stays; the next request tries again
            log.warning("could not refresh the %s: %s", self.name, e)
        finally:  # whatever went wrong, a later request may start the next refresh
            with self._lock:
                if value is not None:
                    self._value, self._at = value, time.monotonic()
                self._running = False
