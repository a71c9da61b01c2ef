"""`conedata clean`: find annotations by named rules, then (only when asked) act on them.

Rules (a crop is selected when it matches every rule given):

    geometry      the annotation has a geometry warning (conedata.geometry)
    overlap:K     its second labeling (second/) is more than K px away at some point
    gold:K        its labeler's mean error on gold crops is over K px (conedata.agreement)
    model:K       a model's prediction (predictions/<name>.json: "keypoints", optional
                  "visibility") is more than K px away at some point
    duplicate     its image has the same bytes as an earlier crop's (by name)
    labeler:NAME  labelled by NAME
    since:DATE    saved on or after DATE (ISO date or time, UTC)

Without an action it is a dry run and writes nothing. `requeue` returns each crop to its labeler
(review state `returned`, with a note naming the rules: the app hands it back first), `reject`
marks it rejected with a reason, `accept` records a review acceptance. Every write keeps the
version it replaces in history/ (so `conedata restore` undoes it) and is conditional on the
ETag read: a labeler's save that lands in between wins, and the crop is reported as skipped.

Acting is idempotent: a crop whose annotation already says what the action would write (returned
by clean for the same rules, accepted, rejected for the same reason) is left alone, with no new
revision nor history file, so a rerun (after a kill, or on purpose) changes nothing it did.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Literal

from . import agreement, geometry, layout
from .labels import overlap, write
from .labels.refusals import Conflict
from .pool import bounded_map
from .schema import REJECT_REASONS, REVIEW_NOTE_MAX, Annotation, SchemaError, iso, parse_annotation
from .storage import NotFound, Store, StoreError, md5_etag
from .validate import Duplicates

BY = "conedata-clean"
Action = Literal["requeue", "reject", "accept"]
RULE_NAMES = ("geometry", "overlap", "gold", "model", "duplicate", "labeler", "since")
THREADS = 16


class CleanError(ValueError):
    """A rule or action that cannot work, or a store with nothing to clean."""


@dataclass(frozen=True)
class Rule:
    name: str
    arg: str | None = None

    def __str__(self) -> str:
        return self.name if self.arg is None else f"{self.name}:{self.arg}"


def parse_rule(text: str) -> Rule:
    """`geometry`, `overlap:K`, ... -> Rule; CleanError naming what is wrong."""
    name, _, arg = text.partition(":")
    if name not in RULE_NAMES:
        raise CleanError(f"unknown rule {text!r}: use one of {', '.join(RULE_NAMES)}")
    if name in ("geometry", "duplicate"):
        if arg:
            raise CleanError(f"rule {name} takes no value (got {text!r})")
        return Rule(name)
    if not arg:
        raise CleanError(f"rule {name} needs a value: {name}:{'NAME' if name == 'labeler' else 'DATE' if name == 'since' else 'K'}")
    if name in ("overlap", "gold", "model"):
        try:
            k = float(arg)
        except ValueError:
            raise CleanError(f"rule {text!r}: K must be a number of px") from None
        if not math.isfinite(k) or k < 0:
            raise CleanError(f"rule {text!r}: K must be a number of px >= 0")
    if name == "since":
        _since(arg)
    return Rule(name, arg)


def _since(arg: str) -> datetime:
    try:
        when = datetime.fromisoformat(arg)
    except ValueError:
        raise CleanError(f"rule since:{arg}: not an ISO date (2026-05-01 or 2026-05-01T12:00)") from None
    return when if when.tzinfo else when.replace(tzinfo=UTC)


@dataclass
class Item:
    """One annotation as read, with why it matched."""

    name: str
    etag: str
    annotation: Annotation
    why: list[str] = field(default_factory=list)
    done: str | None = None  # after acting: "returned" / "rejected" / "accepted" / "skipped: ..."
    # / "left alone: ..." (the annotation already said so)

    def as_json(self) -> dict[str, Any]:
        a = self.annotation
        return {"image": layout.image_key(self.name), "labeler": a.labeler, "status": a.status,
                "revision": a.revision, "why": self.why, "done": self.done}


@dataclass
class Result:
    rules: list[str]
    action: str | None
    scanned: int
    items: list[Item]

    def as_json(self) -> dict[str, Any]:
        return {"rules": self.rules, "action": self.action, "dry_run": self.action is None,
                "scanned": self.scanned, "matched": len(self.items),
                "items": [i.as_json() for i in self.items]}

    def table(self) -> str:
        rows = [f"{'crop':<32} {'labeler':<14} {'status':<9} why"]
        for i in self.items:
            rows.append(f"{i.name:<32} {i.annotation.labeler or '-':<14} {i.annotation.status:<9} "
                        + "; ".join(i.why) + (f"  -> {i.done}" if i.done else ""))
        verb = {"requeue": "returned to their labelers", "reject": "rejected",
                "accept": "accepted"}
        if self.action is None:
            tail = (f"dry run: {len(self.items)} of {self.scanned} annotations match "
                    f"{' and '.join(self.rules) or 'no rule (all)'}; nothing was written "
                    "(act with --requeue, --reject REASON or --accept)")
        else:
            left = sum(1 for i in self.items if i.done and i.done.startswith(LEFT_ALONE))
            skipped = sum(1 for i in self.items if i.done and i.done.startswith("skipped"))
            done = len(self.items) - left - skipped
            tail = (f"{done} of {len(self.items)} matching annotations {verb[self.action]}"
                    + (f", {left} left alone (already {verb[self.action]}"
                       + (" for these rules)" if self.action == "requeue" else ")") if left else "")
                    + (f", {skipped} skipped (changed since read)" if skipped else "")
                    + "; every replaced version is in history/ (conedata restore)")
        return "\n".join([*rows, tail])


# --- reading ---------------------------------------------------------------------------------------


def _read_all(store: Store, threads: int) -> list[Item]:
    names = [n for k in store.list(layout.ANNOTATIONS) if (n := layout.annotation_name(k))]

    def one(name: str) -> Item | None:
        try:
            data, etag = store.get(layout.annotation_key(name))
            return Item(name, etag, parse_annotation(data))
        except (NotFound, SchemaError):
            return None  # gone, or a file validate reports: nothing clean can act on

    return [i for i in bounded_map(one, names, threads) if i is not None]


def _matcher(store: Store, rule: Rule, threads: int) -> Callable[[Item], str | None]:
    """A function saying why an item matches `rule` (None: it does not)."""
    if rule.name == "geometry":
        def geometry_rule(i: Item) -> str | None:
            a = i.annotation
            if a.status != "labeled" or a.keypoints is None:
                return None
            warns = geometry.check(a.keypoints, a.visibility, a.width, a.height, a.color)
            return "geometry: " + ", ".join(sorted({w.code for w in warns})) if warns else None
        return geometry_rule
    if rule.name in ("overlap", "model"):
        k = float(rule.arg or 0)

        def distance_rule(i: Item) -> str | None:
            if i.annotation.status != "labeled":
                return None
            other: Annotation | dict[str, Any] | None
            if rule.name == "overlap":
                second = overlap.read_second(store, i.name)
                other = second[0] if second is not None else None
            else:
                other = agreement.prediction_json(store, i.name)
            if other is None:
                return None
            d = agreement.max_px(other, i.annotation)
            return f"{rule.name}: {d:.2f} px > {k:g}" if d is not None and d > k else None
        return distance_rule
    if rule.name == "gold":
        k = float(rule.arg or 0)
        errors = {who: f.mean_px.get("all") for who, f in
                  agreement.by_labeler(agreement.gold_pairs(store), agreement.DEFAULT_THRESHOLD).items()}
        return lambda i: (f"gold: {i.annotation.labeler} is {e:.2f} px off gold"
                          if (e := errors.get(i.annotation.labeler or "")) is not None and e > k else None)
    if rule.name == "duplicate":
        names = sorted(n for key in store.list(layout.IMAGES) if (n := layout.image_name(key)))
        digests = list(bounded_map(lambda n: md5_etag(store.read(layout.image_key(n))), names, threads))
        dup = {n: p.message for n, p in zip(names, Duplicates().see_all(list(zip(names, digests, strict=True))),
                                           strict=True) if p is not None}
        return lambda i: f"duplicate: {dup[i.name]}" if i.name in dup else None
    if rule.name == "labeler":
        return lambda i: f"labeler: {rule.arg}" if i.annotation.labeler == rule.arg else None
    since = _since(rule.arg or "")
    return lambda i: (f"since: saved {iso(i.annotation.updated_at)}"
                      if i.annotation.updated_at and i.annotation.updated_at >= since else None)


def find(store: Store, rules: Iterable[Rule], *, threads: int = THREADS) -> tuple[int, list[Item]]:
    """(annotations read, those matching every rule); CleanError for a store without crops."""
    rules = list(rules)
    if next(iter(store.list(layout.IMAGES)), None) is None:
        raise CleanError(f"{store.url} holds no crops under {layout.IMAGES}: nothing to clean")
    items = _read_all(store, threads)
    matched = items
    for rule in rules:
        match = _matcher(store, rule, threads)
        kept = []
        for i in matched:
            why = match(i)
            if why:
                i.why.append(why)
                kept.append(i)
        matched = kept
    return len(items), matched


# --- acting ----------------------------------------------------------------------------------------

LEFT_ALONE = "left alone"


def rules_tag(rules: Iterable[str]) -> str:
    """How a requeue note names its rules, the same whatever their order: `(rules a, b)`."""
    return f"(rules {', '.join(sorted(set(rules))) or 'none'})"


def requeue_note(item: Item, rules: Iterable[str]) -> str:
    """The note of a crop clean returns: its rules, then why it matched (REVIEW_NOTE_MAX)."""
    note = f"{BY} {rules_tag(rules)}: {'; '.join(item.why) or 'selected'}"
    return note if len(note) <= REVIEW_NOTE_MAX else note[:REVIEW_NOTE_MAX - 1] + "…"


def already(item: Item, action: Action, reason: str | None, rules: Iterable[str]) -> str | None:
    """Why the annotation already says what `action` would write (None: it does not)."""
    a, review = item.annotation, item.annotation.review
    if action == "requeue" and review is not None and review.state == "returned" \
            and review.by == BY:
        note = review.note or ""
        # Also a note written before the rules were named in it: the same reasons, word for word.
        if note.startswith(f"{BY} {rules_tag(rules)}:") or note == f"{BY}: {'; '.join(item.why)}":
            return f"{LEFT_ALONE}: already returned {rules_tag(rules)}"
    if action == "accept" and review is not None and review.state == "accepted":
        return f"{LEFT_ALONE}: already accepted by {review.by}"
    if action == "reject" and a.status == "rejected" and a.reject_reason == reason:
        return f"{LEFT_ALONE}: already rejected as {reason}"
    return None


def _changed(item: Item, action: Action, reason: str | None, note: str) -> Annotation:
    fields = item.annotation.model_dump(mode="json")
    now = iso(datetime.now(UTC))
    if action == "accept":
        fields["review"] = {"state": "accepted", "by": BY, "at": now, "note": None}
    elif action == "requeue":
        fields["review"] = {"state": "returned", "by": BY, "at": now, "note": note}
    else:
        fields.update(status="rejected", reject_reason=reason, keypoints=None, visibility=None,
                      review=None, edited_by=BY, edit_px=None)
    fields["revision"] = item.annotation.revision + 1
    return parse_annotation(fields)


def act(store: Store, items: list[Item], action: Action, *, reason: str | None = None,
        note: str = "", rules: Iterable[str] = (), threads: int = THREADS) -> None:
    """Apply `action` to each item, conditionally, unless its annotation already says so (for
    a requeue: returned by clean for the same `rules`); sets each item's `done`."""
    rules = list(rules)
    if action == "reject" and reason not in REJECT_REASONS:
        raise CleanError(f"--reject needs one of {', '.join(REJECT_REASONS)}, not {reason!r}")

    def one(item: Item) -> str:
        key = layout.annotation_key(item.name)
        same = already(item, action, reason, rules)
        if same is not None:
            return same
        try:
            data, etag = store.get(key)
        except NotFound:
            return "skipped: removed since read"
        if etag != item.etag:
            return "skipped: saved since read"
        new = _changed(item, action, reason, note or requeue_note(item, rules))
        try:
            write.annotation(store, item.name, new, old=data, etag=etag, before=item.annotation,
                             conflict="saved while cleaning")
        except Conflict as e:
            return f"skipped: {e.message}"
        except StoreError as e:
            return f"skipped: {e}"
        return {"requeue": "returned", "reject": "rejected", "accept": "accepted"}[action]

    for item, done in zip(items, bounded_map(one, items, threads), strict=True):
        item.done = done


def clean(store: Store, rules: Iterable[str], action: Action | None = None, *,
          reason: str | None = None, threads: int = THREADS) -> Result:
    """Find by `rules`; act only when `action` is given (a dry run otherwise)."""
    parsed = [parse_rule(r) for r in rules]
    if action == "reject" and reason not in REJECT_REASONS:
        raise CleanError(f"--reject needs one of {', '.join(REJECT_REASONS)}, not {reason!r}")
    scanned, items = find(store, parsed, threads=threads)
    if action is not None:
        act(store, items, action, reason=reason, rules=[str(r) for r in parsed], threads=threads)
    return Result([str(r) for r in parsed], action, scanned, items)
