"""The save rules of one annotation: who may write it, under which precondition, which fields the
server sets. Flask-free: the API view parses the request, calls `save_annotation` and answers."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Protocol

from . import history, returns
from .layout import annotation_key, image_key
from .refusals import ClaimedByOther, Conflict, NotYours, PreconditionRequired
from .schema import Annotation, SchemaError, parse_annotation
from .storage import NotFound, PreconditionFailed, Store

# Fields only the server writes; a client's values for them are ignored.
SERVER_FIELDS = ("labeler", "updated_at", "revision", "width", "height", "image",
                 "review", "edited_by", "edit_px")


def iso(ts: datetime) -> str:
    return ts.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


class HeldClaim(Protocol):
    """What the rules need of a claim (app.claims.Claim has it)."""

    @property
    def labeler(self) -> str: ...

    @property
    def expires(self) -> float: ...

    def live(self, now: float | None = None) -> bool: ...


@dataclass(frozen=True)
class Precondition:
    """`If-None-Match: *` (a first save) or `If-Match: <etag>` (an update of that version)."""

    if_match: str | None = None
    create: bool = False

    @classmethod
    def from_headers(cls, if_match: str | None, if_none_match: str | None) -> Precondition:
        create = (if_none_match or "").strip() == "*"
        etag = _unquote(if_match)
        if not etag and not create:
            raise PreconditionRequired(
                "send If-None-Match: * for a first save, If-Match: <etag> for later ones")
        return cls(if_match=etag, create=create)


def _unquote(value: str | None) -> str | None:
    if value is None:
        return None
    value = value.strip()
    if value.startswith("W/"):
        value = value[2:]
    return value.strip('"') or None


@dataclass(frozen=True)
class Saved:
    annotation: Annotation
    etag: str
    created: bool
    previous: Annotation | None = field(default=None, compare=False)


def save_annotation(store: Store, name: str, body: Mapping[str, Any], *, labeler: str, role: str,
                    precondition: Precondition, size: tuple[int, int],
                    claim: HeldClaim | None = None,
                    source: Callable[[], str | None] = lambda: None,
                    now: datetime | None = None) -> Saved:
    """Write `body` as the annotation of crop `name` (`size` = its width, height) for `labeler`.

    Raises a `SaveRefused` subclass (claimed by someone else, not this labeler's crop, a stale
    or missing precondition) or `SchemaError` for a body the schema refuses. `source()` gives the
    crop's source when neither the body nor the previous version has one.
    """
    key = image_key(name)
    if claim is not None and claim.live() and claim.labeler != labeler:
        raise ClaimedByOther(f"{key} is claimed by {claim.labeler} until "
                             f"{iso(datetime.fromtimestamp(claim.expires, UTC))}",
                             claimed_by=claim.labeler, expires=claim.expires)
    previous = None
    cur_etag = None
    if not precondition.create:
        # A first save needs no read: the conditional create below fails if a file exists.
        try:
            cur_bytes, cur_etag = store.get(annotation_key(name))
        except NotFound:
            raise Conflict(f"{key} has no annotation to update") from None
        if precondition.if_match != cur_etag:
            again = _saved_before(store, name, body, labeler, precondition, size, cur_bytes, cur_etag)
            if again is not None:
                return again
            raise Conflict(f"{key} changed since you loaded it")
        try:
            previous = parse_annotation(cur_bytes)
        except SchemaError:
            previous = None  # a hand-edited file the schema refuses: this save replaces it
    if (previous is not None and role == "labeler" and previous.labeler
            and previous.labeler != labeler):
        raise NotYours(f"{key} was labelled by {previous.labeler}; only reviewers may edit "
                       "another labeler's crop")

    fields = {k: v for k, v in body.items() if k not in SERVER_FIELDS}
    fields.setdefault("schema_version", 1)
    if "source" not in fields:
        if previous is not None and previous.source:
            fields["source"] = previous.source
        elif src := source():
            fields["source"] = src
    width, height = size
    # A reviewer's edit of another labeler's crop stays that labeler's work (review.edit_fields);
    # any save clears the review, which was of the version it replaces.
    from .review import edit_fields  # review builds on this module's Saved

    fields.update(edit_fields(previous, fields, labeler, role, size))
    fields.update(image=key, width=width, height=height,
                  updated_at=iso(now or datetime.now(UTC)),
                  revision=(previous.revision if previous else 0) + 1)
    ann = parse_annotation(fields)
    if not precondition.create:
        history.keep(store, name, cur_bytes)  # before the write that replaces it
    try:
        etag = returns.write(store, name, previous, ann, lambda: store.put(
            annotation_key(name), ann.to_json(), if_match=cur_etag,
            if_none_match=precondition.create))
    except PreconditionFailed:
        if precondition.create:
            try:
                again = _saved_before(store, name, body, labeler, precondition, size,
                                      *store.get(annotation_key(name)))
            except NotFound:
                again = None
            if again is not None:
                return again
        raise Conflict(f"{key} was saved by someone else meanwhile" if precondition.create
                       else f"{key} changed while saving") from None
    return Saved(ann, etag, precondition.create, previous)


def _saved_before(store: Store, name: str, body: Mapping[str, Any], labeler: str,
                  precondition: Precondition, size: tuple[int, int], cur_bytes: bytes,
                  cur_etag: str) -> Saved | None:
    """The stored annotation if it is this very save, made before: the outbox sends a save
    again when its answer was lost (a 503 after the write, a dropped connection). It is when
    the stored file holds this labeler's body and replaced exactly what the precondition names
    (nothing, for a create; for an update, the version history kept with that ETag)."""
    try:
        current = parse_annotation(cur_bytes)
    except SchemaError:
        return None
    if current.labeler != labeler:
        return None
    fields = {k: v for k, v in body.items() if k not in SERVER_FIELDS}
    fields.setdefault("schema_version", 1)
    fields.setdefault("source", current.source)
    fields.update(image=image_key(name), width=size[0], height=size[1], labeler=labeler,
                  updated_at=current.updated_at, revision=current.revision)
    try:
        if parse_annotation(fields) != current:
            return None
    except SchemaError:
        return None
    if precondition.create:
        replaced = current.revision == 1
    else:
        before = current.revision - 1
        replaced = precondition.if_match is not None and (
            store.etag(history.history_key(name, before)) == precondition.if_match
            or store.etag(history.history_key(name, before, precondition.if_match)) is not None)
    return Saved(current, cur_etag, precondition.create) if replaced else None


# What a labeler's answer holds; the server sets the rest.
LABELING_FIELDS = ("status", "keypoints", "visibility", "color", "reject_reason")


def create_labeling(store: Store, key: str, name: str, body: Mapping[str, Any], *, labeler: str,
                    size: tuple[int, int], taken: str, now: datetime | None = None) -> Saved:
    """Store a labeling of crop `name` at `key` once (a second labeling, a gold answer); a
    Conflict saying `taken` if one is there already. Never touches `annotations/`."""
    fields = {k: v for k, v in body.items() if k in LABELING_FIELDS}
    fields.update(schema_version=1, image=image_key(name), width=size[0], height=size[1],
                  labeler=labeler, updated_at=iso(now or datetime.now(UTC)), revision=1)
    ann = parse_annotation(fields)
    try:
        etag = store.put(key, ann.to_json(), if_none_match=True)
    except PreconditionFailed:
        raise Conflict(f"{image_key(name)} {taken}") from None
    return Saved(ann, etag, True)
