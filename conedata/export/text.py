"""The text of release records: coordinates, CSV cells and JSON strings, written by hand.

These run for every output image; the json and csv machinery was a large part of the per-crop
cost, so the common cases are formatted directly and give the same text as the libraries would.
"""

from __future__ import annotations

import csv
import io
import json
import re
from collections.abc import Iterable, Sequence
from typing import Any

DECIMALS = 4  # 1/10000 px: far below labelling precision, and short, stable text


def csv_row(values: Sequence[Any]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(values)
    return buf.getvalue()


_NEEDS_QUOTES = re.compile(r'[,"\r\n]')


def cell(v: str) -> str:
    """A CSV field, quoted only when it must be (as the csv module's minimal quoting)."""
    return '"' + v.replace('"', '""') + '"' if _NEEDS_QUOTES.search(v) else v


_JSON_PLAIN = re.compile(r'[ !#-\[\]-~]*')


def json_str(v: str) -> str:
    """`json.dumps(v)` for a str, without its call overhead when nothing needs escaping."""
    return f'"{v}"' if _JSON_PLAIN.fullmatch(v) else json.dumps(v)


_FIXED = f"%.{DECIMALS}f"


def number_texts(values: Iterable[float]) -> dict[float, str]:
    """`num` of each distinct value: the rotations of a crop share their values (x, y, W - x,
    H - y). One % formats them all, cheaper than one % per value."""
    uniq = list(dict.fromkeys(values))
    texts = dict(zip(uniq, [t.rstrip("0").rstrip(".")
                            for t in ((_FIXED + " ") * len(uniq) % tuple(uniq)).split()], strict=True))
    if "-0" in texts.values() or "" in texts.values():  # -0.00001 gives "-0", 0.0 gives ""
        texts = {v: "0" if t in ("-0", "") else t for v, t in texts.items()}
    return texts


def num(v: float) -> str:
    """A coordinate as text: at most DECIMALS places, no trailing zeros, never -0."""
    return number_texts((v,))[v]
