"""Errors: one JSON shape for the API, one HTML page for the rest, never a traceback."""

from __future__ import annotations

import logging
from typing import Any

from flask import Flask, Response, jsonify, render_template, request
from werkzeug.exceptions import HTTPException, InternalServerError

from conedata.schema import SchemaError
from conedata.storage import InvalidKey, NotFound, StoreError, StoreUnavailable

from .throttle import Throttled

log = logging.getLogger("conedata.app")


class ConfigError(ValueError):
    """A configuration the app cannot start with (key, users file, store); one-line message."""


def error_response(status: int, message: str, details: Any = None, **extra: Any) -> Response:
    """`{"error": <HTTP phrase>, "message": ..., "details": ...}` with `status`."""
    from http import HTTPStatus

    body = {"error": HTTPStatus(status).phrase, "message": message, "details": details, **extra}
    resp = jsonify(body)
    resp.status_code = status
    return resp


def _wants_json() -> bool:
    return request.path.startswith("/api/") or request.accept_mimetypes.best == "application/json"


def _render(status: int, message: str, details: Any = None) -> Any:
    if _wants_json():
        return error_response(status, message, details)
    return render_template("error.html", status=status, message=message), status


def init_app(app: Flask) -> None:
    @app.errorhandler(HTTPException)
    def _http(e: HTTPException) -> Any:
        if e.code == 413:
            return _render(413, f"request body larger than {app.config['MAX_CONTENT_LENGTH']} bytes")
        resp = _render(e.code or 500, e.description or "")
        return resp

    # Store errors name keys, folders and endpoints: the log gets them, never the client.
    @app.errorhandler(StoreUnavailable)
    def _unavailable(e: StoreUnavailable) -> Any:
        log.warning("store unavailable: %s", e)
        resp = _render(503, "the store is unavailable, try again shortly")
        if isinstance(resp, Response):
            resp.headers["Retry-After"] = "5"
        return resp

    @app.errorhandler(InvalidKey)
    def _invalid_key(e: InvalidKey) -> Any:
        return _render(400, f"invalid key: {e}")

    @app.errorhandler(NotFound)
    def _not_found(e: NotFound) -> Any:
        return _render(404, f"not found: {e}")

    @app.errorhandler(SchemaError)
    def _schema(e: SchemaError) -> Any:
        return _render(400, "invalid annotation", e.messages)

    @app.errorhandler(StoreError)
    def _store(e: StoreError) -> Any:
        # Bucket missing, access denied: the operator must act; the labeler can only wait.
        log.error("store error: %s", e)
        return _render(503, "the store refused the request; the server log has the details")

    @app.errorhandler(Throttled)
    def _throttled(e: Throttled) -> Any:
        resp = _render(429, str(e))
        if isinstance(resp, Response):
            resp.headers["Retry-After"] = str(e.seconds)
        return resp

    @app.errorhandler(InternalServerError)
    def _internal(e: InternalServerError) -> Any:
        return _render(500, "internal error; the server log has the details")
