"""`conedata serve`: gunicorn (or Flask's development server) over create_app."""

from __future__ import annotations

import gc
from pathlib import Path
from typing import Any

from gunicorn.app.base import BaseApplication

from .auth import is_loopback, secret_key_for


class ServeError(ValueError):
    """A serve option that cannot work; the CLI shows the message."""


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

        # A request makes thousands of short-lived objects and few cycles: the default
        # collection every 700 allocations cost 2.5% of the server's CPU [measured].
        gc.set_threshold(10_000, 10, 10)
        return create_app(self.app_config)


def app_config(
    *, store: str, endpoint_url: str | None, users: Path | None, no_auth: bool, host: str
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
                              "SERVED": True}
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
        "worker_class": "gthread",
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
