"""The crops a labeler skipped lately, kept in their session cookie: whichever process answers
their next request knows them, so a skipped crop does not come back to them soon.

A process's memory cannot hold this (each request of a labeler may land on another worker or
machine), and the store would cost a request on every `next`. The cookie is signed like the rest
of the session, and bounded: the newest skips that fit in `MAX_CHARS` characters of names and
are younger than `KEEP_SECONDS`.
"""

from __future__ import annotations

import time

from flask import session

KEEP_SECONDS = 3600.0
MAX_CHARS = 1500  # of names: the whole cookie must stay well under the browsers' 4 KB
KEY = "skipped"


def _kept(now: float) -> list[tuple[str, float]]:
    got = session.get(KEY)
    if not isinstance(got, list):
        return []
    out = []
    for item in got:
        if (isinstance(item, list) and len(item) == 2 and isinstance(item[0], str)
                and isinstance(item[1], int | float) and now - item[1] < KEEP_SECONDS):
            out.append((item[0], float(item[1])))
    return out


def remember(name: str) -> None:
    """`name` was skipped by this session's labeler now."""
    now = time.time()
    kept = [(n, at) for n, at in _kept(now) if n != name] + [(name, now)]
    chars, fit = 0, []
    for n, at in reversed(kept):  # the newest first, while they fit
        chars += len(n)
        if chars > MAX_CHARS:
            break
        fit.append([n, round(at)])
    session[KEY] = fit[::-1]


def recent() -> list[str]:
    """The names skipped lately by this session's labeler."""
    return [n for n, _ in _kept(time.time())]
