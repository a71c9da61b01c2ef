"""The gunicorn worker `conedata serve` runs: gunicorn's gthread worker, which neither a slow
client nor an uneven share of the connections can stall.

Stock gthread hands a connection to a thread as soon as its first bytes arrive, and the thread
then blocks until the whole request head (and later the body) is in: four clients on bad Wi-Fi
took every thread of a server. Here a thread only ever reads what has already arrived, without
blocking; until a request is complete (head, and a body of up to MAX_BODY) the connection waits
in the worker's poller, holding no thread. A request must be complete within REQUEST_TIMEOUT of
its first byte, with no pause longer than gunicorn's keep-alive time, or it is cut off.

gunicorn's stock gevent worker also keeps slow clients off threads, but served SeaweedFS at half
the rate with four times the p95 in an A/B on bench/bench_app.py (see the commit), so this
stays a gthread worker. It relies on gthread internals of gunicorn 27 (the _DEFER result, TConn,
the parser's unreader), hence the pin in pyproject.toml; tests/test_worker.py checks each.
"""

from __future__ import annotations

import contextlib
import gc
import re
import socket
import time
from multiprocessing.sharedctypes import RawArray, RawValue
from typing import Any

from gunicorn.workers import gthread
from gunicorn.workers.gthread import ThreadWorker

from . import MAX_BODY

REQUEST_TIMEOUT = 10.0
# Heads are a few hundred bytes; past this the parser gets them (and refuses them) at once.
MAX_HEAD = 64 * 1024
_LENGTH = re.compile(rb"\r\ncontent-length:[ \t]*(\d+)[ \t]*\r\n", re.IGNORECASE)
_CHUNKED = re.compile(rb"\r\ntransfer-encoding:[^\r\n]*chunked", re.IGNORECASE)
_TIMED_OUT = (b"HTTP/1.1 408 Request Timeout\r\nConnection: close\r\nContent-Type: text/plain"
              b"\r\nContent-Length: 30\r\n\r\nthe request came too slowly.\r\n")

# A keep-alive connection stays with the worker that accepted it, and which worker wins the
# accept is luck: twenty busy labelers sat 16/4 on two workers, and the one with 16 queued
# several times longer. So a worker holding more than its share of the connections stops
# accepting, and every connection is closed after this many requests (the client reconnects to
# a worker with room, at the cost of one handshake).
REQUESTS_PER_CONNECTION = 100
# A worker whose count is older than this (stopped, or frozen) is left out of the shares.
STALE_SECONDS = 5.0
HELD_BACK_POLL = 0.02
# Answers up to this size go to the kernel at once, so a labeler's slow download does not hold
# a thread either (a crop is a few to a few hundred KB; Linux caps it at twice wmem_max).
SEND_BUFFER = 1 << 20
SLOTS = 256  # more than the workers of any reload (old and new run side by side for a while)


def complete(data: bytes) -> bool:
    """Whether `data` holds a whole request: its head, and its body if it has a length."""
    end = data.find(b"\r\n\r\n")
    if end < 0:
        return len(data) > MAX_HEAD
    head = data[:end + 2]
    if _CHUNKED.search(head):
        return True  # rare (browsers send lengths); app.bodies.BodyDeadline bounds its read
    length = _LENGTH.search(head)
    if length is None:
        return True
    want = int(length.group(1))
    # A body over the limit is refused unread (413): the head is enough.
    return want > MAX_BODY or len(data) - (end + 4) >= want


class _Shares:
    """Each worker's open connections, in memory the master shares with every worker it forks."""

    def __init__(self) -> None:
        self.counts = RawArray("q", SLOTS)
        self.stamps = RawArray("d", SLOTS)  # time.monotonic() is one clock for all processes
        # Slots ever taken: `fair` runs on every turn of a worker's loop; reading all 256
        # slots each time would cost more than the rest of the turn.
        self.used = RawValue("q", 0)

    def take(self) -> int | None:
        """A slot for a worker about to be forked (in the master: one at a time)."""
        now = time.monotonic()
        for i in range(SLOTS):
            if self.stamps[i] < now - STALE_SECONDS:  # never used, or its worker is gone
                # Counted from now, while it boots: the others leave it its share meanwhile.
                self.counts[i], self.stamps[i] = 0, now
                self.used.value = max(self.used.value, i + 1)
                return i
        return None

    def publish(self, slot: int, count: int) -> None:
        self.counts[slot], self.stamps[slot] = count, time.monotonic()

    def fair(self, count: int) -> bool:
        """Whether a worker with `count` connections is at or below the mean of live workers."""
        fresh = time.monotonic() - STALE_SECONDS
        n = self.used.value
        live = [c for c, t in zip(self.counts[:n], self.stamps[:n], strict=True) if t > fresh]
        return not live or count * len(live) <= sum(live)


class Worker(ThreadWorker):
    """gunicorn's gthread worker that reads requests without blocking a thread and takes only
    its share of the connections (`gunicorn --worker-class app.worker.Worker`)."""

    _shares: _Shares | None = None
    _held_back = False  # not accepting only because it holds more than its share

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)  # in the master, just before the fork
        if Worker._shares is None:
            Worker._shares = _Shares()
        self.slot = Worker._shares.take()

    def init_process(self) -> None:
        # A request makes thousands of short-lived objects and few cycles: collecting every
        # 700 allocations costs a busy server a few percent of its CPU.
        gc.set_threshold(10_000, 10, 10)
        for listener in self.sockets:  # accepted sockets inherit it
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER)
        super().init_process()

    # --- reading a request without blocking ---------------------------------------------------

    def handle(self, conn: Any) -> Any:
        if self.cfg.is_ssl:
            return super().handle(conn)
        try:
            ready = self._read_ahead(conn)
        except OSError:
            return False  # reset by the client: closed
        if ready is None:
            return False
        if not ready:
            started = getattr(conn, "request_started", None)
            if conn.held and started is not None and time.monotonic() - started > REQUEST_TIMEOUT:
                self._timed_out(conn)
                return False
            return gthread._DEFER  # the poller wakes us when more arrives
        return super().handle(conn)

    def _read_ahead(self, conn: Any) -> bool | None:
        """Read what has arrived; True once a whole request is in the parser's buffer, False
        if more is due, None if the client closed first."""
        held = getattr(conn, "held", b"")
        if conn.parser is not None:  # kept alive: the last request may have read ahead
            held += conn.parser.unreader.take_buffered()
        closed = False
        conn.sock.setblocking(False)
        while not complete(held):
            try:
                more = conn.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                break
            if not more:
                closed = True
                break
            if not held:
                conn.request_started = time.monotonic()
            held += more
        if not held:
            conn.held = b""
            return None if closed else False
        if not (closed or complete(held)):
            conn.held = held
            return False
        conn.held, conn.request_started = b"", None
        conn.init()  # makes the parser (and sets the socket blocking) on a new connection
        conn.sock.setblocking(True)
        conn.parser.unreader.unread(held)
        conn.data_ready = True  # nothing to wait for
        return True

    def _timed_out(self, conn: Any) -> None:
        self.log.info("request from %s came too slowly: closed", conn.client)
        with contextlib.suppress(OSError):
            conn.sock.send(_TIMED_OUT)

    # --- the share of connections -----------------------------------------------------------

    def handle_request(self, req: Any, conn: Any) -> Any:
        conn.served = getattr(conn, "served", 0) + 1
        if conn.served >= REQUESTS_PER_CONNECTION:
            req.must_close = True  # answered with "Connection: close"
        return super().handle_request(req, conn)

    def _fair(self) -> bool:
        return self.slot is None or self._shares is None or self._shares.fair(self.nr_conns)

    def set_accept_enabled(self, enabled: bool) -> None:
        # The run loop calls this on every turn while accepting is off, so it asks again.
        fair = self._fair()
        self._held_back = enabled and not fair
        super().set_accept_enabled(enabled and fair)

    def wait_for_and_dispatch_events(self, timeout: float) -> None:
        if self.slot is not None and self._shares is not None:
            self._shares.publish(self.slot, self.nr_conns)
            if self._accepting and not self._fair():
                super().set_accept_enabled(False)
                self._held_back = True
        if self._held_back:
            # An idle worker would otherwise sleep a second before it sees that the others
            # have caught up, and a new connection would wait for it.
            timeout = min(timeout, HELD_BACK_POLL)
        super().wait_for_and_dispatch_events(timeout)
