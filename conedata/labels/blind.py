"""Gold and overlap crops are blind: a labeler sees, and corrects, her own labeling of them only.

A crop's labelings lie apart: its annotation (`annotations/`, the first labeling), an overlap
crop's second labeling (`second/`) and each labeler's answer on a gold crop
(`gold-answers/<name>/<labeler>.json`). They are compared (conedata.agreement), so a labeler who
did not make a crop's annotation must never see it, nor the gold label, on a gold or overlap
crop; she is shown her own labeling wherever it lies, and her correction goes there. Reviewers
see everything. Flask-free: the API views ask here what to show and where a save goes.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from functools import partial
from typing import Any

from .. import layout
from ..schema import Annotation
from ..storage import Store
from . import gold, overlap
from .saving import Saved, update_labeling


@dataclass(frozen=True)
class Own:
    """A labeler's own labeling of a crop that is not its annotation."""

    key: str  # where it is stored
    record: str  # its name under `history/<name>/`, where its replaced versions are kept
    annotation: Annotation
    etag: str


def own_labeling(store: Store, name: str, labeler: str) -> Own | None:
    """`labeler`'s gold answer on crop `name`, else her second labeling of it; None if neither."""
    if got := gold.read_answer(store, name, labeler):
        return Own(layout.gold_answer_key(name, labeler),
                   f"{layout.GOLD_ANSWERS}{labeler}", *got)
    got = overlap.read_second(store, name)
    if got is not None and got[0].labeler == labeler:
        return Own(layout.second_key(name), layout.SECOND.rstrip("/"), *got)
    return None


def is_blind(store: Store, name: str, overlap_fraction: float) -> bool:
    """Whether crop `name` is a gold or overlap crop, whose labelings other labelers must not see
    (a second labeling made under an older fraction counts too)."""
    return (overlap.in_overlap(name, overlap_fraction) or gold.is_gold(store, name)
            or store.etag(layout.second_key(name)) is not None)


def corrects(store: Store, own: Own, name: str, if_match: str) -> bool:
    """Whether a save on the version `if_match` names is a correction of `own`: its ETag, or the
    one of the version it replaced (a correction that landed, sent again)."""
    return own.etag == if_match or store.etag(
        layout.kept_labeling_key(name, own.record, own.annotation.revision - 1)) == if_match


def correct(store: Store, own: Own, name: str, body: Any, *, labeler: str,
            size: tuple[int, int], if_match: str, now: datetime | None = None) -> Saved:
    """Save `labeler`'s correction `body` of `own`, her gold answer or second labeling of crop
    `name`, on the version whose ETag is `if_match`; a Conflict if hers changed since."""
    return update_labeling(store, own.key, name, body, labeler=labeler, size=size,
                           if_match=if_match, now=now,
                           kept_at=partial(layout.kept_labeling_key, name, own.record))
