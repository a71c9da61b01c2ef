"""The save rules on their own, without Flask: preconditions, claims, ownership, server fields."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from datetime import UTC, datetime

import pytest

from conedata.labels import refusals
from conedata.labels.refusals import ClaimedByOther, Conflict, NotYours, PreconditionRequired
from conedata.labels.saving import Precondition, save_annotation
from conedata.layout import annotation_key
from conedata.schema import SchemaError
from conedata.storage import Store

NAME = "c0001.png"
SIZE = (40, 60)
NOW = datetime(2026, 1, 2, 3, 4, 5, 678000, tzinfo=UTC)
CREATE = Precondition(create=True)


def labeled(**extra: object) -> dict[str, object]:
    return {"status": "labeled", "color": "blue_cone", "visibility": [2] * 6,
            "keypoints": [[5, 55], [9, 35], [15, 18], [25, 18], [31, 35], [35, 55]], **extra}


@dataclass(frozen=True)
class FakeClaim:
    labeler: str
    expires: float

    def live(self, now: float | None = None) -> bool:
        return self.expires > (time.time() if now is None else now)


def save(store: Store, body: dict[str, object], who: str = "ann", role: str = "labeler",
         pre: Precondition = CREATE, **kw: object):
    return save_annotation(store, NAME, body, labeler=who, role=role, precondition=pre,
                           size=SIZE, now=NOW, **kw)  # type: ignore[arg-type]


def test_a_first_save_sets_the_server_fields_and_ignores_the_clients(store: Store) -> None:
    got = save(store, labeled(labeler="mallory", revision=99, width=1, image="x.png"),
               source=lambda: "frame_7.jpg")
    assert got.created and got.previous is None
    stored = json.loads(store.get(annotation_key(NAME))[0])
    assert stored["labeler"] == "ann" and stored["revision"] == 1
    assert (stored["width"], stored["height"], stored["image"]) == (40, 60, "cone_img/c0001.png")
    assert stored["updated_at"] == "2026-01-02T03:04:05.678000Z"
    assert stored["source"] == "frame_7.jpg"
    assert store.get(annotation_key(NAME))[1] == got.etag


def test_an_update_needs_the_current_etag_and_keeps_the_source(store: Store) -> None:
    first = save(store, labeled(source="frame_1.jpg"))
    with pytest.raises(Conflict, match="was saved by someone else meanwhile"):
        save(store, labeled(color="yellow_cone"))  # the same body again is a retry: test_save_retry
    with pytest.raises(Conflict, match="changed since you loaded it"):
        save(store, labeled(), pre=Precondition(if_match="not-the-etag"))
    second = save(store, {"status": "rejected", "reject_reason": "blurry"},
                  pre=Precondition(if_match=first.etag), source=lambda: "never asked")
    assert not second.created and second.previous == first.annotation
    assert second.annotation.revision == 2 and second.annotation.source == "frame_1.jpg"


def test_an_update_of_nothing_is_a_conflict(local_store: Store) -> None:
    with pytest.raises(Conflict, match="has no annotation to update"):
        save(local_store, labeled(), pre=Precondition(if_match="abc"))


def test_only_reviewers_edit_another_labelers_crop(local_store: Store) -> None:
    etag = save(local_store, labeled()).etag
    with pytest.raises(NotYours, match="labelled by ann") as e:
        save(local_store, labeled(), who="bob", pre=Precondition(if_match=etag))
    assert e.value.status == 403
    got = save(local_store, labeled(), who="rev", role="reviewer", pre=Precondition(if_match=etag))
    # A reviewer's edit stays the labeler's work and names the reviewer as its editor.
    assert (got.annotation.labeler, got.annotation.edited_by) == ("ann", "rev")
    assert got.annotation.revision == 2 and got.annotation.edit_px == [0.0] * 6


def test_a_live_claim_of_someone_else_refuses_and_an_expired_one_does_not(
        local_store: Store) -> None:
    with pytest.raises(ClaimedByOther, match="claimed by bob") as e:
        save(local_store, labeled(), claim=FakeClaim("bob", time.time() + 60))
    assert e.value.status == 409 and e.value.extra["claimed_by"] == "bob"
    assert local_store.etag(annotation_key(NAME)) is None
    assert save(local_store, labeled(), claim=FakeClaim("ann", time.time() + 60)).created
    assert save(local_store, labeled(), claim=FakeClaim("bob", time.time() - 1),
                pre=Precondition(if_match=local_store.etag(annotation_key(NAME)))).etag


def test_a_body_the_schema_refuses_writes_nothing(local_store: Store) -> None:
    with pytest.raises(SchemaError):
        save(local_store, labeled(visibility=[2] * 5))
    assert local_store.etag(annotation_key(NAME)) is None


def test_a_stored_file_the_schema_refuses_can_be_replaced(local_store: Store) -> None:
    etag = local_store.put(annotation_key(NAME), b'{"status": "what"}')
    got = save(local_store, labeled(), who="bob", pre=Precondition(if_match=etag))
    assert got.previous is None and got.annotation.revision == 1


@pytest.mark.parametrize(("if_match", "if_none_match", "want"), [
    (None, "*", Precondition(None, True)),
    ('"abc"', None, Precondition("abc", False)),
    ('W/"abc"', None, Precondition("abc", False)),
    (None, " * ", Precondition(None, True)),
])
def test_preconditions_from_headers(if_match: str | None, if_none_match: str | None,
                                    want: Precondition) -> None:
    assert Precondition.from_headers(if_match, if_none_match) == want


@pytest.mark.parametrize(("if_match", "if_none_match"), [(None, None), ('""', None), (None, "x")])
def test_a_save_without_a_precondition_is_refused(if_match: str | None,
                                                  if_none_match: str | None) -> None:
    with pytest.raises(PreconditionRequired) as e:
        Precondition.from_headers(if_match, if_none_match)
    assert e.value.status == 428


@pytest.mark.parametrize(("refusal", "status"), [
    (refusals.BadReview, 400), (refusals.NotYours, 403), (refusals.NotReviewer, 403),
    (refusals.NothingToReview, 404), (refusals.ClaimedByOther, 409), (refusals.InvalidFile, 409),
    (refusals.Conflict, 412), (refusals.PreconditionRequired, 428), (refusals.SaveRefused, 400),
])
def test_each_refusal_carries_its_status(refusal: type[refusals.SaveRefused], status: int) -> None:
    e = refusal("not now", claimed_by="bob")
    assert isinstance(e, refusals.SaveRefused)
    assert (e.status, e.message, str(e), e.extra) == (status, "not now", "not now", {"claimed_by": "bob"})
