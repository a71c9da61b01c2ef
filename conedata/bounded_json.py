"""JSON read within bounds: the parser for what the store holds (annotations through
`schema.parse_annotation`, second labelings, gold labels and answers, predictions, and the app's
own claims, returned and second-labeling markers and stats batches) and for request bodies.

An annotation nests three levels ({"keypoints": [[x, y], ...]}) and its numbers have a few
digits; a stored file may hold anything, and a recursing parser or a float() of a 400-digit
integer must fail here, as the file's problem, not deep in whatever reads it next.

Not through here: the index snapshot (its pydantic models) and the files conedata writes for
itself outside the store (a release's manifest and labels, a build config), with `json.loads`.
"""

from __future__ import annotations

import json
from typing import Any

MAX_JSON_DEPTH = 8
MAX_INT_DIGITS = 18
MAX_INT = 10**MAX_INT_DIGITS - 1  # also fits the 64-bit integers of SQLite and NumPy


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise ValueError(f"number {text[:12]}... has more than {MAX_INT_DIGITS} digits")
    return int(text)


def _depth(value: Any) -> int:
    """How deeply `value` nests lists and objects, counted without recursion."""
    deepest, todo = 0, [(value, 1)]
    while todo:
        item, depth = todo.pop()
        if isinstance(item, dict | list):
            deepest = max(deepest, depth)
            if depth > MAX_JSON_DEPTH:
                break
            todo += [(v, depth + 1) for v in (item.values() if isinstance(item, dict) else item)]
    return deepest


def load_json(data: bytes | str) -> Any:
    """The JSON value in `data`; ValueError if it is not JSON, nests deeper than MAX_JSON_DEPTH
    or holds an integer of more than MAX_INT_DIGITS digits. NaN passes (the schema names it)."""
    try:
        value = json.loads(data, parse_int=_bounded_int)
    except RecursionError:
        raise ValueError(f"nested more than {MAX_JSON_DEPTH} levels deep") from None
    if _depth(value) > MAX_JSON_DEPTH:
        raise ValueError(f"nested more than {MAX_JSON_DEPTH} levels deep")
    return value
