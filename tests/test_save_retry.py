"""A save sent again after its answer was lost (the outbox's retry) is the same save: its first
answer again, never a 412 to the labeler and never a second revision (issue 16 item 11)."""

from __future__ import annotations

import pytest
from test_saving import CREATE, NAME, labeled, save

from conedata.labels import history
from conedata.labels.refusals import Conflict
from conedata.labels.saving import Precondition
from conedata.layout import annotation_key
from conedata.storage import Store


def test_a_create_sent_again_is_the_first_save(store: Store) -> None:
    first = save(store, labeled())
    again = save(store, labeled())
    assert (again.etag, again.annotation, again.created) == (first.etag, first.annotation, True)
    assert again.annotation.revision == 1 and history.versions(store, NAME) == []


def test_an_update_sent_again_is_the_first_update(store: Store) -> None:
    first = save(store, labeled())
    update = Precondition(if_match=first.etag)
    second = save(store, labeled(color="yellow_cone"), pre=update)
    again = save(store, labeled(color="yellow_cone"), pre=update)
    assert (again.etag, again.annotation.revision) == (second.etag, 2)
    assert store.get(annotation_key(NAME))[1] == second.etag
    assert [v.revision for v in history.versions(store, NAME)] == [1]  # kept once


@pytest.mark.parametrize("change", [
    {"body": labeled(color="orange_cone")},  # other points or colour: a real conflict
    {"who": "bob", "role": "reviewer"},  # another user's save of the same body
])
def test_anything_else_is_still_a_conflict(store: Store, change: dict) -> None:
    first = save(store, labeled())
    save(store, labeled(color="yellow_cone"), pre=Precondition(if_match=first.etag))
    change = dict(change)  # the parameter itself is shared by every store's run
    body = change.pop("body", labeled(color="yellow_cone"))
    with pytest.raises(Conflict):
        save(store, body, pre=Precondition(if_match=first.etag), **change)
    with pytest.raises(Conflict):
        save(store, body if "who" not in change else labeled(color="yellow_cone"), pre=CREATE,
             **change)


def test_a_stale_etag_that_history_never_held_is_a_conflict(store: Store) -> None:
    first = save(store, labeled())
    save(store, labeled(color="yellow_cone"), pre=Precondition(if_match=first.etag))
    with pytest.raises(Conflict, match="changed since you loaded it"):
        save(store, labeled(color="yellow_cone"), pre=Precondition(if_match="0" * 32))
