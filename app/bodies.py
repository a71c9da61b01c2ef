"""Request bodies: the one place the app parses the JSON a client sent."""

from __future__ import annotations

import io
import json
import time
from typing import Any

from flask import abort, request

from conedata.bounded_json import load_json


class BadBody(ValueError):
    """A body that is not JSON the API can take; the message says why, in one line."""


def parse_json(raw: bytes) -> Any:
    """The JSON document in `raw`; BadBody for anything else, too deep, or with huge numbers
    (the bounds are the schema's: a body is read as a stored annotation is)."""
    try:
        return load_json(raw)
    except (ValueError, UnicodeDecodeError) as e:
        message = str(e)
        if isinstance(e, json.JSONDecodeError | UnicodeDecodeError):
            message = f"not valid JSON: {e}"
        raise BadBody(message) from None


def json_body(*, required: bool = True) -> Any:
    """This request's JSON body ({} if empty and not `required`); 400 with the reason if bad."""
    raw = request.get_data(cache=True)
    if not raw.strip():
        if required:
            abort(400, "empty request body: send JSON")
        return {}
    try:
        return parse_json(raw)
    except BadBody as e:
        abort(400, f"request body is not JSON the API takes: {e}")


class BodyDeadline:
    """WSGI middleware: a request's body is read whole, within `timeout` seconds, before the
    app sees it; a client slower than that is answered 408 and its connection closed. (The
    server bounds the wait for a request's head; nothing else bounds the body's.)"""

    def __init__(self, app: Any, *, limit: int, timeout: float) -> None:
        self.app, self.limit, self.timeout = app, limit, timeout

    def __call__(self, environ: dict[str, Any], start_response: Any) -> Any:
        length = environ.get("CONTENT_LENGTH") or ""
        chunked = "chunked" in environ.get("HTTP_TRANSFER_ENCODING", "").lower()
        if not chunked and (not length.isdigit() or int(length) == 0 or int(length) > self.limit):
            return self.app(environ, start_response)  # nothing to read, or refused unread (413)
        body = self._read(environ, None if chunked else int(length))
        if body is None:
            start_response("408 Request Timeout", [
                ("Content-Type", "application/json"), ("Connection", "close"),
                ("Content-Length", str(len(_TIMED_OUT)))])
            return [_TIMED_OUT]
        environ["wsgi.input"] = io.BytesIO(body)
        environ["CONTENT_LENGTH"] = str(len(body))  # over the limit: the app answers 413
        environ.pop("HTTP_TRANSFER_ENCODING", None)
        return self.app(environ, start_response)

    def _read(self, environ: dict[str, Any], length: int | None) -> bytes | None:
        """The body (at most limit + 1 bytes), or None if it did not come in time."""
        stream, sock = environ["wsgi.input"], environ.get("gunicorn.socket")
        deadline = time.monotonic() + self.timeout
        prior = sock.gettimeout() if sock is not None else None
        chunks, got = [], 0
        want = self.limit + 1 if length is None else length
        try:
            while got < want:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                if sock is not None:
                    sock.settimeout(left)
                chunk = stream.read(min(want - got, 65536))
                if not chunk:
                    break
                chunks.append(chunk)
                got += len(chunk)
        except TimeoutError:
            return None
        finally:
            if sock is not None:
                sock.settimeout(prior)
        return b"".join(chunks)


_TIMED_OUT = json.dumps({"error": "Request Timeout", "message": "the request body came too "
                         "slowly; send it again", "details": None}).encode()
