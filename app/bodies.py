"""Request bodies: the one place the app parses the JSON a client sent."""

from __future__ import annotations

import json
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
