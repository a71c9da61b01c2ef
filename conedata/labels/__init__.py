"""The label rules: who may save and edit a crop's annotation (`saving`), its review (`review`),
the returned crops' markers (`returns`), its kept versions and `restore` (`history`), gold and
overlap crops (`gold`, `overlap`), blind labelings (`blind`) and the typed refusals
(`refusals`), around the one writer of `annotations/<name>.json` (`write`).

Layered bottom up, with no import back: refusals, returns; write; history, saving; review, gold,
overlap; blind. `app/` and `cli.py` import what they need from here.
"""

from __future__ import annotations

from ..roles import REVIEWER_ROLES
from . import blind, gold, history, overlap, refusals, returns, review, saving, write
from .gold import GoldError
from .gold import add as add_gold
from .history import HistoryError, restore
from .overlap import in_overlap
from .refusals import ClaimedByOther, Conflict, SaveRefused
from .returns import Returned, is_returned
from .review import review_annotation
from .saving import Precondition, Saved, save_annotation

__all__ = [
    "REVIEWER_ROLES", "ClaimedByOther", "Conflict", "GoldError", "HistoryError", "Precondition",
    "Returned", "SaveRefused", "Saved", "add_gold", "blind", "gold", "history", "in_overlap",
    "is_returned", "overlap", "refusals", "restore", "returns", "review", "review_annotation",
    "save_annotation", "saving", "write",
]
