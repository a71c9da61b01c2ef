"""The labeling app: a Flask factory over one conedata store."""

from __future__ import annotations

import os
import threading
from collections.abc import Mapping
from typing import Any

from flask import Flask, current_app
from werkzeug.middleware.proxy_fix import ProxyFix

from conedata.storage import Store, open_store

# Big enough for any annotation (about 1 KB), small enough that nobody can stream junk at us.
MAX_BODY = 64 * 1024
DEFAULT_CLAIM_TTL = 600.0
# What a long-running server does and a test's short-lived app does not: claim ahead and release
# in background threads (warming the crop listing at start), hand crops out in shuffled order,
# and write the last labeling timings at exit.
SERVING = {"CLAIM_AHEAD": True, "SHUFFLE": True, "STATS_AT_EXIT": True}


def _env_config() -> dict[str, Any]:
    """The configuration `gunicorn 'app:create_app()'` gets: environment variables only."""
    env = os.environ
    config: dict[str, Any] = {"STORE": env.get("CONEDATA_STORE", "./data"), **SERVING}
    endpoint = env.get("CONEDATA_ENDPOINT_URL") or env.get("AWS_ENDPOINT_URL")
    if endpoint:
        config["ENDPOINT_URL"] = endpoint
    if env.get("CONEDATA_USERS"):
        config["USERS_FILE"] = env["CONEDATA_USERS"]
    config["NO_AUTH"] = env.get("CONEDATA_NO_AUTH", "").lower() in ("1", "true", "yes")
    if env.get("CONEDATA_SECRET_FILE"):
        config["SECRET_FILE"] = env["CONEDATA_SECRET_FILE"]
    for key in ("OVERLAP", "GOLD_RATE"):  # conedata serve --overlap F --gold-rate R
        if env.get(f"CONEDATA_{key}"):
            config[key] = float(env[f"CONEDATA_{key}"])
    if env.get("CONEDATA_CLAIM_TTL"):
        config["CLAIM_TTL"] = float(env["CONEDATA_CLAIM_TTL"])
    if env.get("CONEDATA_SECURE_COOKIES", "").lower() in ("1", "true", "yes"):
        config["SESSION_COOKIE_SECURE"] = True
    config["BEHIND_PROXY"] = env.get("CONEDATA_BEHIND_PROXY", "").lower() in ("1", "true", "yes")
    return config


def create_app(config: Mapping[str, Any] | None = None) -> Flask:
    """Create the labeling app.

    `config` keys: STORE (folder, s3:// URL or a Store object), ENDPOINT_URL, USERS_FILE,
    NO_AUTH, SECRET_KEY or SECRET_FILE, CLAIM_TTL (seconds), CLAIM_AHEAD, SHUFFLE, ORDER ("name", or "uncertain": least confident predictions first) and
    STATS_AT_EXIT (see SERVING; off unless given), BODY_TIMEOUT (seconds), BEHIND_PROXY (a TLS proxy in
    front: trust its X-Forwarded-* headers, Secure cookies), SESSION_COOKIE_SECURE. Without `config` everything comes
    from CONEDATA_* environment variables (what the Dockerfile and `conedata serve` use).
    """
    app = Flask(__name__)
    app.config.from_mapping(
        STORE="./data",
        ENDPOINT_URL=None,
        USERS_FILE=None,
        NO_AUTH=False,
        SECRET_FILE=None,
        CLAIM_TTL=DEFAULT_CLAIM_TTL,
        MAX_CONTENT_LENGTH=MAX_BODY,
        SESSION_COOKIE_HTTPONLY=True,
        SESSION_COOKIE_SAMESITE="Lax",
        SESSION_COOKIE_NAME="conedata_session",
        SESSION_REFRESH_EACH_REQUEST=False,  # no re-signed cookie on every API call
        BEHIND_PROXY=False,
        BODY_TIMEOUT=10.0,
    )
    app.config.from_mapping(dict.fromkeys(SERVING, False))
    app.config.update(_env_config() if config is None else dict(config))
    from .bodies import BodyDeadline

    app.wsgi_app = BodyDeadline(app.wsgi_app, limit=MAX_BODY,  # type: ignore[method-assign]
                                timeout=float(app.config["BODY_TIMEOUT"]))
    if app.config["BEHIND_PROXY"]:
        # One proxy in front terminates TLS: trust its X-Forwarded-For (the address logins
        # are throttled by), -Proto and -Host, and send the session cookie over HTTPS only.
        app.wsgi_app = ProxyFix(app.wsgi_app, x_for=1, x_proto=1, x_host=1)  # type: ignore[method-assign]
        app.config["SESSION_COOKIE_SECURE"] = True
    app.json.sort_keys = False  # type: ignore[attr-defined]

    from . import auth

    if not app.config.get("SECRET_KEY"):
        app.config["SECRET_KEY"] = auth.secret_key(app)
    if not app.config["NO_AUTH"] and not app.config["USERS_FILE"]:
        raise auth.ConfigError(
            "no users file: pass USERS_FILE (conedata serve --users FILE) or NO_AUTH on loopback"
        )

    store = app.config["STORE"]
    if not isinstance(store, Store):
        store = open_store(str(store), app.config["ENDPOINT_URL"])
    app.extensions["store"] = store

    from .claims import ClaimQueue
    from .index import AnnotationIndex
    from .stats import StatsLog

    ahead = bool(app.config["CLAIM_AHEAD"])
    app.extensions["claims"] = ClaimQueue(store, ttl=float(app.config["CLAIM_TTL"]),
                                          background_release=ahead,
                                          shuffle=bool(app.config["SHUFFLE"]), ahead=ahead,
                                          order=app.config.get("ORDER") or "name")
    if ahead:
        threading.Thread(target=app.extensions["claims"].warm, name="conedata-warm",
                         daemon=True).start()
        app.extensions["claims"].start_housekeeping()
    app.extensions["index"] = AnnotationIndex(store)
    from .tasks import DEFAULT_GOLD_RATE, DEFAULT_RETURN_GRACE, Tasks

    app.extensions["tasks"] = Tasks(
        app.extensions["claims"], app.extensions["index"],
        return_grace=float(app.config.get("RETURN_GRACE", DEFAULT_RETURN_GRACE)),
        overlap=float(app.config.get("OVERLAP", 0.0)),
        gold_rate=float(app.config.get("GOLD_RATE", DEFAULT_GOLD_RATE)))
    app.extensions["stats"] = StatsLog(store, flush_at_exit=bool(app.config["STATS_AT_EXIT"]))
    app.extensions["users"] = auth.Users(app.config["USERS_FILE"])

    from . import api, errors, pages

    app.extensions["image_cache"] = api.ImageCache()

    app.register_blueprint(pages.bp)
    app.register_blueprint(api.bp)
    auth.init_app(app)
    errors.init_app(app)
    return app


def get_store() -> Store:
    """The store of the running app."""
    return current_app.extensions["store"]
