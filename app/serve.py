"""`conedata serve`: gunicorn (or Flask's development server) over create_app."""

from __future__ import annotations

import errno
import os
import signal
import socket
import sys
from pathlib import Path
from typing import Any

from gunicorn import sock as gsock
from gunicorn.app.base import BaseApplication
from gunicorn.arbiter import Arbiter

from . import SERVING
from .auth import is_loopback, read_users, secret_key_for
from .errors import ConfigError


class ServeError(ConfigError):
    """A serve option that cannot work; the CLI shows the message."""


def default_threads(store_url: str) -> int:
    """Threads per worker: two on a folder, whose requests are CPU work that more threads only
    queue for the GIL; sixteen on S3, whose requests mostly wait on the network. Few threads are
    enough because no client, however slow, holds one while it sends or receives (worker.py)."""
    return 16 if str(store_url).startswith("s3://") else 2


KEEPALIVE = 5


class _Arbiter(Arbiter):
    """gunicorn's master, stopping on Ctrl-C as on SIGTERM: each worker finishes the requests
    it is answering (a save completes) and closes idle connections within gunicorn's 2 s linger.
    gunicorn's own SIGINT is a quick stop by SIGQUIT, and a worker that also got the terminal's
    SIGINT ran its quit handler twice, re-entering the thread pool's lock: it hung until SIGKILL
    ("Perhaps out of memory?") 10 s later."""

    def handle_int(self) -> None:
        raise StopIteration  # what handle_term does: run() halts, gracefully


def _worker_ignores_sigint(worker: Any) -> None:
    """The terminal's Ctrl-C reaches the workers too; only the master's SIGTERM stops them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class _Gunicorn(BaseApplication):
    def __init__(self, config: dict[str, Any], options: dict[str, Any],
                 listener: socket.socket) -> None:
        self.app_config = config
        self.options = options
        self.listener = listener
        super().__init__()

    def run(self) -> None:
        arbiter = _Arbiter(self)
        kind = gsock.TCP6Socket if self.listener.family == socket.AF_INET6 else gsock.TCPSocket
        # The socket the CLI bound (and printed the port of): gunicorn listens on it as given.
        arbiter.LISTENERS = [kind(self.listener.getsockname(), arbiter.cfg, arbiter.log,
                                  fd=os.dup(self.listener.fileno()))]
        self.listener.close()
        try:
            arbiter.run()
        except RuntimeError as e:
            print(f"\nError: {e}\n", file=sys.stderr)
            sys.exit(1)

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
        raise ServeError(f"--no-auth (CONEDATA_NO_AUTH) is only allowed on a loopback address, "
                         f"not {host!r} (in a container too); make users with "
                         "`conedata users add NAME --role labeler`")
    if not no_auth:
        if users is None:
            raise ServeError("pass --users FILE or CONEDATA_USERS (made by `conedata users "
                             "add`) or, on loopback, --no-auth")
        check_users_file(users)
    config: dict[str, Any] = {"STORE": store, "ENDPOINT_URL": endpoint_url,
                              "USERS_FILE": str(users) if users else None, "NO_AUTH": no_auth,
                              "BEHIND_PROXY": behind_proxy, **SERVING}
    if os.environ.get("CONEDATA_SECURE_COOKIES", "").lower() in ("1", "true", "yes"):
        config["SESSION_COOKIE_SECURE"] = True
    if os.environ.get("CONEDATA_SECRET_FILE"):
        config["SECRET_FILE"] = os.environ["CONEDATA_SECRET_FILE"]
    from flask import Flask

    # Made once here, before the workers fork, so every worker signs cookies with one key.
    config["SECRET_KEY"] = secret_key_for(config, Flask("app").instance_path)
    return config


def check_users_file(users: Path) -> None:
    """ServeError unless `users` is a users file with users that this process can read, in a
    folder it can write (session generations and failed logins are kept beside it)."""
    if not users.exists():
        raise ServeError(f"users file {users} does not exist; make it with "
                         f"`conedata users add NAME --users {users}`")
    try:
        found = read_users(users)
    except PermissionError:
        raise ServeError(f"users file {users} is not readable by this server (uid {os.getuid()}"
                         "); run it as the file's owner (docker run --user \"$(id -u):$(id -g)"
                         "\") or let it read the file") from None
    except (OSError, ValueError) as e:
        raise ServeError(f"cannot read users file {users}: {e}") from None
    if not found:
        raise ServeError(f"users file {users} has no users; add one with "
                         f"`conedata users add NAME --users {users}`")
    folder = users.resolve().parent
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ServeError(f"the folder of the users file, {folder}, is not writable by this "
                         f"server (uid {os.getuid()}): logouts and failed logins are kept there")


def bind(host: str, port: int) -> socket.socket:
    """A socket bound to host:port (port 0: a free one, getsockname() says which), not yet
    listening; ServeError in one line if that cannot be (a busy port above all)."""
    if os.environ.get("WERKZEUG_RUN_MAIN") and os.environ.get("WERKZEUG_SERVER_FD"):
        # --debug's reloaded child: its parent bound the port and hands its socket down.
        return socket.socket(fileno=os.dup(int(os.environ["WERKZEUG_SERVER_FD"])))
    try:
        family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
    except socket.gaierror:
        raise ServeError(f"cannot serve on {host!r}: not an address or a known host name "
                         "(--host)") from None
    listener = socket.socket(family, socket.SOCK_STREAM)
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        listener.bind((host, port))
    except OSError as e:
        listener.close()
        if e.errno == errno.EADDRINUSE:
            raise ServeError(f"port {port} is in use on {host}: stop what serves there or pass "
                             "another --port (0 picks a free one)") from None
        if e.errno == errno.EACCES:
            raise ServeError(f"port {port} needs root on this machine: pass a --port above 1023")\
                from None
        if e.errno == errno.EADDRNOTAVAIL:
            raise ServeError(f"cannot serve on {host}: not an address of this machine (--host)")\
                from None
        raise ServeError(f"cannot serve on {host}:{port}: {e.strerror}") from None
    return listener


def run(config: dict[str, Any], *, listener: socket.socket, workers: int, threads: int,
        debug: bool, access_log: bool = False) -> None:
    """Serve on `listener` (from `bind`) until interrupted."""
    host, port = listener.getsockname()[:2]
    if debug:
        from . import create_app

        listener.close()  # Flask's server binds its own (its reloader's child inherits that)
        create_app(config).run(host=host, port=port, debug=True)
        return
    _Gunicorn(config, gunicorn_options(host=host, port=port, workers=workers, threads=threads,
                                       access_log=access_log), listener).run()


def gunicorn_options(*, host: str, port: int, workers: int, threads: int,
                     access_log: bool) -> dict[str, Any]:
    """The gunicorn settings of `conedata serve`."""
    from .worker import Worker

    bind = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    return {
        "bind": bind,
        "workers": workers,
        "worker_class": Worker,
        "threads": threads,
        "timeout": 60,
        "graceful_timeout": 10,
        # Also the longest pause allowed within a request being sent (worker.py).
        "keepalive": KEEPALIVE,
        # gunicornc's socket is one path per user by default: a second server would take it
        # over and the first one's exit delete it. conedata serve does without.
        "control_socket_disable": True,
        "errorlog": "-",
        "loglevel": "info",
        "accesslog": "-" if access_log else None,
        "proc_name": "conedata",
        "post_worker_init": _worker_ignores_sigint,
    }
