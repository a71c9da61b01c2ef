"""`bounded_map`: a map over a thread pool, in order, holding a bounded window of results."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from typing import TypeVar

THREADS = 32

T = TypeVar("T")
R = TypeVar("R")


def bounded_map(
    fn: Callable[[T], R], items: Iterable[T], threads: int = THREADS, window: int = 0,
    pool: Executor | None = None,
) -> Iterator[R]:
    """`map(fn, items)` on a thread pool (or the `pool` passed), in order, with at most `window`
    results held. A `pool` passed in is used and left running (its threads keep their store
    connections)."""
    window = window or threads * 4
    if pool is None:
        with ThreadPoolExecutor(threads) as own:
            yield from bounded_map(fn, items, threads, window, own)
        return
    pending: deque[Future[R]] = deque()
    for item in items:
        pending.append(pool.submit(fn, item))
        if len(pending) >= window:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()
