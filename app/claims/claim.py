"""A claim as stored in `claims/<name>.json`: who labels a crop, until when."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field

from conedata.bounded_json import load_json
from conedata.labels import gold, overlap
from conedata.layout import IMAGES as IMG_PREFIX
from conedata.layout import annotation_key
from conedata.schema import Annotation, SchemaError, iso, parse_annotation
from conedata.storage import NotFound, Store


@dataclass(frozen=True)
class Claim:
    """One labeler's exclusive hold on one crop until `expires` (a Unix time)."""

    name: str
    labeler: str
    claimed_at: float
    expires: float
    etag: str | None = None
    # In this process's memory only: `next` has handed it to the labeler already, who may have
    # saved it since through another server process.
    handed: bool = field(default=False, compare=False)
    # In memory only: a claim on a returned crop (handed out by app.tasks, with the reviewer's
    # note): it counts for the cap, but the plain queue never resumes it.
    task: bool = field(default=False, compare=False)

    @property
    def image(self) -> str:
        return IMG_PREFIX + self.name

    def live(self, now: float | None = None) -> bool:
        return self.expires > (time.time() if now is None else now)

    def ended_by(self, ann: Annotation | None) -> bool:
        """Whether `ann`, the crop's annotation, is a save by this claim's holder made since the
        claim was: that save ended the claim, whether its file is deleted yet or not. (A returned
        crop's annotation is its labeler's too, but older than her claim on it.)"""
        if ann is None or ann.updated_at is None or not self.labeler:
            return False
        return (self.labeler in (ann.labeler, ann.edited_by)
                and ann.updated_at.timestamp() >= self.claimed_at)

    def to_json(self) -> bytes:
        return json.dumps({
            "image": self.image, "labeler": self.labeler,
            "claimed_at": iso(self.claimed_at), "expires_at": iso(self.expires),
            "claimed_ts": self.claimed_at, "expires_ts": self.expires,
        }).encode()

    @classmethod
    def parse(cls, name: str, data: bytes, etag: str | None) -> Claim:
        try:
            d = load_json(data)
            return cls(name, str(d["labeler"]), float(d["claimed_ts"]), float(d["expires_ts"]), etag)
        except (ValueError, KeyError, TypeError):
            # An unreadable claim protects nothing: treat it as long expired.
            return cls(name, "", 0.0, 0.0, etag)


def stored_annotation(store: Store, name: str) -> tuple[bool, Annotation | None]:
    """(whether crop `name` has an annotation file, the annotation if the schema takes it)."""
    try:
        data, _ = store.get(annotation_key(name))
    except NotFound:
        return False, None
    try:
        return True, parse_annotation(data)
    except SchemaError:
        return True, None


def ending_save(store: Store, claim: Claim, ann: Annotation | None) -> Annotation | None:
    """The save by `claim`'s holder that ended it, given the crop's annotation `ann`: that
    annotation, or her gold answer or second labeling of the crop made since the claim (where
    app.tasks sends the saves of gold and overlap crops, which have an annotation already);
    None while the claim is not over."""
    if claim.ended_by(ann):
        return ann
    if ann is None:  # no annotation yet (or one the schema refuses): no task's save either
        return None
    for got in (gold.read_answer(store, claim.name, claim.labeler),
                overlap.read_second(store, claim.name)):
        if got is not None and claim.ended_by(got[0]):
            return got[0]
    return None
