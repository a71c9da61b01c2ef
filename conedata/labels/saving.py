"""The save rules of one annotation: who may write it (and edit another's), under which
precondition, which fields the server sets. Flask-free: the API view parses the request, calls
`save_annotation` and answers; the write itself is conedata.labels.write's."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Protocol

from .. import metrics
from ..layout import annotation_key, crop_info_key, history_key, image_key
from ..roles import LABELER, REVIEWER_ROLES
from ..schema import Annotation, SchemaError, iso, parse_annotation, parse_crop_info
from ..storage import NotFound, Store, TooLarge, norm_etag
from . import returns, write
from .refusals import ClaimedByOther, Conflict, NotYours, PreconditionRequired

# Fields only the server writes; a client's values for them are ignored.
SERVER_FIELDS = ("labeler", "updated_at", "revision", "width", "height", "image",
                 "review", "edited_by", "edit_px", "last_return")


# A crop record (`crops/<name>.json`) is a few hundred bytes; more is not one.
CROP_INFO_MAX = 64 * 1024




def moved_px(before: Annotation, after: Mapping[str, Any],
             size: tuple[int, int]) -> list[float | None] | None:
    """How far each point of `after` is from `before`'s, in px (None where either has no point)."""
    points, vis = after.get("keypoints"), after.get("visibility")
    if before.keypoints is None or before.visibility is None or points is None or vis is None:
        return None
    try:
        got = metrics.compare([points], [before.keypoints], [before.visibility], size,
                              found_visibility=[vis])
    except ValueError:  # no point placed in both, or a body the schema will refuse anyway
        return None
    return [None if math.isnan(d) else round(float(d), 3) for d in got.distances[0]]


def edit_fields(previous: Annotation | None, body: Mapping[str, Any], user: str, role: str,
                size: tuple[int, int]) -> dict[str, Any]:
    """The `labeler`, `edited_by` and `edit_px` of a save by `user` replacing `previous`.

    A reviewer saving another labeler's crop is recorded as its editor; the labeler keeps the
    name (and the crop in their figures). The labeler's own saves clear both edit fields.
    """
    if (previous is not None and previous.labeler and previous.labeler != user
            and role in REVIEWER_ROLES):
        return {"labeler": previous.labeler, "edited_by": user,
                "edit_px": moved_px(previous, body, size), "review": None}
    return {"labeler": user, "edited_by": None, "edit_px": None, "review": None}


def crop_source(store: Store, name: str) -> str | None:
    """The source frame `crops/<name>.json` records for crop `name`, None without one: the
    build fills a missing source from the same record."""
    try:
        info = parse_crop_info(store.read(crop_info_key(name), limit=CROP_INFO_MAX))
    except (NotFound, TooLarge):
        return None
    return info.source if info is not None else None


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
        etag = norm_etag(if_match) or None
        if not etag and not create:
            raise PreconditionRequired(
                "send If-None-Match: * for a first save, If-Match: <etag> for later ones")
        return cls(if_match=etag, create=create)


@dataclass(frozen=True)
class Saved:
    annotation: Annotation
    etag: str
    created: bool
    previous: Annotation | None = field(default=None, compare=False)


def save_annotation(store: Store, name: str, body: Mapping[str, Any], *, labeler: str, role: str,
                    precondition: Precondition, size: tuple[int, int],
                    claim: HeldClaim | None = None,
                    source: Callable[[], str | None] | None = None,
                    now: datetime | None = None, return_grace: float | None = None,
                    overlap: float = 0.0) -> Saved:
    """Write `body` as the annotation of crop `name` (`size` = its width, height) for `labeler`.

    Raises a `SaveRefused` subclass (claimed by someone else, not this labeler's crop, a stale
    or missing precondition) or `SchemaError` for a body the schema refuses. `source()` gives the
    crop's source when neither the body nor the previous version has one (by default the one
    `crops/<name>.json` records, as the build takes it). A crop returned more
    than `return_grace` seconds ago is any labeler's to redo (None: only its own labeler's).
    `overlap`: the app's overlap fraction (an overlap crop's first labeling gets its marker).
    """
    key = image_key(name)
    if claim is not None and claim.live() and claim.labeler != labeler:
        raise ClaimedByOther(f"{key} is claimed by {claim.labeler} until "
                             f"{iso(claim.expires)}",
                             claimed_by=claim.labeler, expires=claim.expires)
    previous = None
    cur_bytes: bytes | None = None  # the version this save replaces (None: a first save)
    cur_etag: str | None = None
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
    if (previous is not None and role == LABELER and previous.labeler
            and previous.labeler != labeler
            and not returns.open_to_anyone(previous, return_grace,
                                           now.timestamp() if now else None)):
        raise NotYours(f"{key} was labelled by {previous.labeler}; only reviewers may edit "
                       "another labeler's crop")

    fields = {k: v for k, v in body.items() if k not in SERVER_FIELDS}
    fields.setdefault("schema_version", 1)
    if not fields.get("source"):  # none sent (or null, or ""): the build's rule, kept here
        if previous is not None and previous.source:
            fields["source"] = previous.source
        elif src := (source or (lambda: crop_source(store, name)))():
            fields["source"] = src
    if "prelabel" not in fields and previous is not None and previous.prelabel is not None:
        # Where the label started (a model draft, accepted or corrected) stays on record through
        # later edits, a reviewer's or the labeler's own, which send none.
        fields["prelabel"] = previous.prelabel.model_dump(mode="json")
    width, height = size
    # A reviewer's edit of another labeler's crop stays that labeler's work (edit_fields);
    # any save clears the review, which was of the version it replaces.
    fields.update(edit_fields(previous, fields, labeler, role, size))
    fields.update(image=key, width=width, height=height,
                  updated_at=iso(now or datetime.now(UTC)),
                  revision=(previous.revision if previous else 0) + 1)
    ann = parse_annotation(fields)
    try:
        written = write.annotation(
            store, name, ann, old=cur_bytes, etag=cur_etag, before=previous, overlap=overlap,
            conflict=f"{key} was saved by someone else meanwhile" if precondition.create
            else f"{key} changed while saving")
    except Conflict:
        if precondition.create:
            try:
                again = _saved_before(store, name, body, labeler, precondition, size,
                                      *store.get(annotation_key(name)))
            except NotFound:
                again = None
            if again is not None:
                return again
        raise
    return Saved(written.annotation or ann, written.etag, precondition.create, previous)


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
    if not fields.get("source"):
        fields["source"] = current.source
    if "prelabel" not in fields and current.prelabel is not None:
        fields["prelabel"] = current.prelabel.model_dump(mode="json")  # kept, as save_annotation does
    fields.update(image=image_key(name), width=size[0], height=size[1], labeler=labeler,
                  updated_at=current.updated_at, revision=current.revision)
    if current.last_return is not None:  # the writer's, never the body's
        fields["last_return"] = current.last_return.model_dump(mode="json")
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
            store.etag(history_key(name, before)) == precondition.if_match
            or store.etag(history_key(name, before, precondition.if_match)) is not None)
    return Saved(current, cur_etag, precondition.create) if replaced else None


# What a labeler's answer holds; the server sets the rest.
LABELING_FIELDS = ("status", "keypoints", "visibility", "color", "reject_reason")


def create_labeling(store: Store, key: str, name: str, body: Mapping[str, Any], *, labeler: str,
                    size: tuple[int, int], taken: str, now: datetime | None = None) -> Saved:
    """Store a labeling of crop `name` at `key` once (a second labeling, a gold answer); a
    Conflict saying `taken` if one is there already, unless it is this very save, sent again
    because its answer was lost. Never touches `annotations/`."""
    fields = {k: v for k, v in body.items() if k in LABELING_FIELDS}
    fields.update(schema_version=1, image=image_key(name), width=size[0], height=size[1],
                  labeler=labeler, updated_at=iso(now or datetime.now(UTC)), revision=1)
    ann = parse_annotation(fields)
    try:
        etag = write.labeling(store, key, ann, old=None, etag=None,
                              conflict=f"{image_key(name)} {taken}")
    except Conflict:
        try:
            data, etag = store.get(key)
            there = parse_annotation(data)
        except (NotFound, SchemaError):
            there = None
        if there is not None and there == ann.model_copy(update={"updated_at": there.updated_at}):
            return Saved(there, etag, True)
        raise
    return Saved(ann, etag, True)


def update_labeling(store: Store, key: str, name: str, body: Mapping[str, Any], *,
                    labeler: str, size: tuple[int, int], if_match: str,
                    kept_at: Callable[[int, str | None], str],
                    now: datetime | None = None) -> Saved:
    """Replace `labeler`'s own labeling of crop `name` at `key` (her second labeling, her gold
    answer) with `body`, on the version whose ETag is `if_match`. The version replaced is kept
    first at `kept_at(revision, None)` (`kept_at(revision, etag)` if another file has that
    revision). A Conflict if it is not hers or changed since; a retry of this very update that
    did land is recognised as such, as `save_annotation` recognises one."""
    try:
        cur_bytes, cur_etag = store.get(key)
        previous = parse_annotation(cur_bytes)
    except (NotFound, SchemaError):
        raise Conflict(f"{image_key(name)} has no labeling of yours to correct") from None
    if previous.labeler != labeler:
        raise Conflict(f"{image_key(name)} has no labeling of yours to correct")
    fields = {k: v for k, v in body.items() if k in LABELING_FIELDS}
    fields.update(schema_version=1, image=image_key(name), width=size[0], height=size[1],
                  labeler=labeler)
    ann = parse_annotation({**fields, "updated_at": iso(now or datetime.now(UTC)),
                            "revision": previous.revision + 1})  # a bad body: SchemaError
    if cur_etag != if_match:
        again = ann.model_copy(update={"updated_at": previous.updated_at,
                                       "revision": previous.revision})
        if again == previous and store.etag(kept_at(previous.revision - 1, None)) == if_match:
            return Saved(previous, cur_etag, False)
        raise Conflict(f"{image_key(name)} changed since you loaded it")
    etag = write.labeling(store, key, ann, old=cur_bytes, etag=cur_etag, kept_at=kept_at,
                          conflict=f"{image_key(name)} changed while saving")
    return Saved(ann, etag, False, previous)
