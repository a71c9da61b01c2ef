"""`conedata serve`: gunicorn (or Flask's development server) over create_app."""

from __future__ import annotations

import gc
import os
import socket
import time
from multiprocessing.sharedctypes import RawArray, RawValue
from pathlib import Path
from typing import Any

from gunicorn.app.base import BaseApplication
from gunicorn.workers import gthread
from gunicorn.workers.gthread import ThreadWorker

from .auth import is_loopback, secret_key_for
from .errors import ConfigError


class ServeError(ConfigError):
    """A serve option that cannot work; the CLI shows the message."""


# A keep-alive connection stays with the worker that accepted it, and which worker wins the
# accept is luck: twenty busy labelers sat 16/4 on two workers, and the one with 16 queued
# four times longer [measured: p95 60 ms at 16/4, 33 ms at 10/10]. So a worker holding more
# than its share of the connections stops accepting, and every connection is closed after this
# many requests (the client reconnects to a worker with room, at the cost of one handshake).
REQUESTS_PER_CONNECTION = 100
# A worker whose count is older than this (stopped, or frozen) is left out of the shares.
STALE_SECONDS = 5.0
HELD_BACK_POLL = 0.02
# A new connection's first bytes may be late (a browser's speculative preconnect, a slow link):
# gunicorn holds a thread up to 5 s for them before it leaves the socket to its poller, and a
# worker has only a few threads. After this long, the poller waits for them instead.
FIRST_DATA_WAIT = 0.05
# Answers up to this size go to the kernel at once, so a labeler's slow download does not hold
# a thread either (a crop is a few to a few hundred KB; Linux caps it at twice wmem_max).
SEND_BUFFER = 1 << 20
SLOTS = 256  # more than the workers of any reload (old and new run side by side for a while)


class _Shares:
    """Each worker's open connections, in memory the master shares with every worker it forks."""

    def __init__(self) -> None:
        self.counts = RawArray("q", SLOTS)
        self.stamps = RawArray("d", SLOTS)  # time.monotonic() is one clock for all processes
        # Slots ever taken: `fair` runs on every turn of a worker's loop, and reading all 256
        # slots one by one cost 10 us a turn, 1-2% of a busy server's CPU [measured].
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


class Worker(ThreadWorker):  # type: ignore[misc]
    """gunicorn's gthread worker that takes only its share of the connections
    (`gunicorn --worker-class app.serve.Worker`; `conedata serve` uses it)."""

    _shares: _Shares | None = None
    _held_back = False  # not accepting only because it holds more than its share

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)  # in the master, just before the fork
        if Worker._shares is None:
            Worker._shares = _Shares()
        self.slot = Worker._shares.take()

    def init_process(self) -> None:
        # A request makes thousands of short-lived objects and few cycles: the default
        # collection every 700 allocations cost 2.5% of the server's CPU [measured].
        gc.set_threshold(10_000, 10, 10)
        gthread.DEFAULT_WORKER_DATA_TIMEOUT = FIRST_DATA_WAIT  # read by each handle()
        for listener in self.sockets:  # accepted sockets inherit it
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER)
        super().init_process()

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


def default_threads(store_url: str) -> int:
    """Threads per worker: two on a folder, whose requests are CPU work that more threads only
    queue for the GIL (p95 under 20 busy labelers 38 ms at 2, 51-54 at 4, 48-68 at 8, in
    alternating runs [measured]); sixteen on S3, whose requests mostly wait on the network.
    Few threads are enough because neither an idle connection nor a slow download holds one
    (FIRST_DATA_WAIT, SEND_BUFFER)."""
    return 16 if str(store_url).startswith("s3://") else 2


class _Gunicorn(BaseApplication):  # type: ignore[misc]
    def __init__(self, config: dict[str, Any], options: dict[str, Any]) -> None:
        self.app_config = config
        self.options = options
        super().__init__()

    def load_config(self) -> None:
        for key, value in self.options.items():
            self.cfg.set(key, value)

    def load(self) -> Any:
        # Each worker builds its own app (and its own boto3 client) after the fork.
        from . import create_app

        return create_app(self.app_config)


def app_config(
    *, store: str, endpoint_url: str | None, users: Path | None, no_auth: bool, host: str,
    behind_proxy: bool = False,
) -> dict[str, Any]:
    """The create_app config for these options; ServeError for unsafe or impossible ones."""
    if no_auth and users:
        raise ServeError("pass either --users FILE or --no-auth, not both")
    if no_auth and not is_loopback(host):
        raise ServeError(f"--no-auth is only allowed on a loopback address, not {host!r}; "
                         "make users with `conedata users add NAME --role labeler`")
    if not no_auth:
        if users is None:
            raise ServeError("pass --users FILE (made by `conedata users add`) or, on loopback, "
                             "--no-auth")
        if not users.exists():
            raise ServeError(f"users file {users} does not exist; make it with "
                             f"`conedata users add NAME --users {users}`")
    config: dict[str, Any] = {"STORE": store, "ENDPOINT_URL": endpoint_url,
                              "USERS_FILE": str(users) if users else None, "NO_AUTH": no_auth,
                              "SERVED": True, "BEHIND_PROXY": behind_proxy}
    if os.environ.get("CONEDATA_SECURE_COOKIES", "").lower() in ("1", "true", "yes"):
        config["SESSION_COOKIE_SECURE"] = True
    from flask import Flask

    # Made once here, before the workers fork, so every worker signs cookies with one key.
    config["SECRET_KEY"] = secret_key_for(config, Flask("app").instance_path)
    return config


def run(config: dict[str, Any], *, host: str, port: int, workers: int, threads: int,
        debug: bool, access_log: bool = False) -> None:
    """Serve until interrupted."""
    if debug:
        from . import create_app

        create_app(config).run(host=host, port=port, debug=True)
        return
    bind = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    options = {
        "bind": bind,
        "workers": workers,
        "worker_class": Worker,
        "threads": threads,
        "timeout": 60,
        "graceful_timeout": 10,
        "keepalive": 5,
        "errorlog": "-",
        "loglevel": "info",
        "accesslog": "-" if access_log else None,
        "proc_name": "conedata",
    }
    _Gunicorn(config, options).run()
