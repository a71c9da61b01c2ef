"""Request bodies: the one place the app parses the JSON a client sent."""

from __future__ import annotations

import io
import json
import time
from typing import Any

from flask import abort, request

# An annotation is three levels deep ({"keypoints": [[x, y], ...]}); nothing the API takes
# needs more, and a parser that recurses must never be handed thousands of levels.
MAX_DEPTH = 8
# A coordinate or size has a few digits; Python would read a 4,000-digit one, and then every
# float() of it fails far from here.
MAX_INT_DIGITS = 18


class BadBody(ValueError):
    """A body that is not JSON the API can take; the message says why, in one line."""


def _int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise BadBody(f"number {text[:12]}... has more than {MAX_INT_DIGITS} digits")
    return int(text)


def _depth(value: Any) -> int:
    """How deeply `value` nests lists and objects (iteratively: no recursion to exhaust)."""
    deepest, todo = 0, [(value, 1)]
    while todo:
        item, depth = todo.pop()
        if isinstance(item, dict | list):
            deepest = max(deepest, depth)
            if depth > MAX_DEPTH:
                break
            todo += [(v, depth + 1) for v in (item.values() if isinstance(item, dict) else item)]
    return deepest


def parse_json(raw: bytes) -> Any:
    """The JSON document in `raw`; BadBody for anything else, too deep, or with huge numbers."""
    try:
        value = json.loads(raw, parse_int=_int)  # NaN passes: the schema names its point
    except RecursionError:
        raise BadBody(f"JSON nested more than {MAX_DEPTH} levels deep") from None
    except (ValueError, UnicodeDecodeError) as e:  # BadBody is a ValueError too
        raise BadBody(str(e) if isinstance(e, BadBody) else f"not valid JSON: {e}") from None
    if _depth(value) > MAX_DEPTH:
        raise BadBody(f"JSON nested more than {MAX_DEPTH} levels deep")
    return value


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
