"""At most one background task per labeler at a time, on a thread pool of each (forked) process:
how a served queue claims a labeler's next crop before they ask for it."""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any


class PerLabeler:
    """Runs `submit`ted tasks in the background, one per labeler; `wait` joins a running one."""

    def __init__(self, threads: int = 16, name: str = "conedata-ahead") -> None:
        self._threads, self._name = threads, name
        self._lock = threading.Lock()
        self._pool: ThreadPoolExecutor | None = None
        self._pid: int | None = None
        self._running: dict[str, Future[None]] = {}

    def busy(self, labeler: str) -> bool:
        with self._lock:
            return labeler in self._running

    def wait(self, labeler: str, timeout: float) -> bool:
        """Wait (up to `timeout` s) for `labeler`'s task if one runs; whether one did."""
        with self._lock:
            running = self._running.get(labeler)
        if running is None:
            return False
        with contextlib.suppress(Exception):  # the task reports its own failures
            running.result(timeout=timeout)
        return True

    def submit(self, labeler: str, fn: Callable[..., None], *args: Any) -> None:
        """Run `fn(*args)` in the background unless a task of `labeler`'s is running."""
        with self._lock:
            if labeler in self._running:
                return
            if self._pool is None or self._pid != os.getpid():  # first use in this process
                self._pool = ThreadPoolExecutor(self._threads, thread_name_prefix=self._name)
                self._pid = os.getpid()
                self._running = {}
            fut = self._pool.submit(fn, *args)
            self._running[labeler] = fut
        fut.add_done_callback(lambda _: self._done(labeler, fut))

    def _done(self, labeler: str, fut: Future[None]) -> None:
        with self._lock:
            if self._running.get(labeler) is fut:
                del self._running[labeler]
