"""Issue 28 item 1: near the end of a large store `next` walks the crops left, not every crop the
cursor has passed (the lap drops the names known saved), and a freed crop saved since is dropped
from the freed queue instead of being walked on every claim."""

from __future__ import annotations

from app.claims import ClaimQueue
from app.claims.listing import COMPACT_AFTER
from conedata.layout import annotation_key, image_key
from conedata.storage import LocalStore


def test_the_lap_holds_the_crops_left_and_every_one_is_still_handed_out(
        local_store: LocalStore) -> None:
    names = [f"c_{i:05d}.jpg" for i in range(COMPACT_AFTER * 4)]
    free = set(names[::97])
    for n in names:
        local_store.put(image_key(n), b"x", durable=False)
        if n not in free:
            local_store.put(annotation_key(n), b"{}", durable=False)
    q = ClaimQueue(local_store)
    got = set()
    while (c := q.next(f"lab{len(got)}")) is not None:
        got.add(c.name)
    assert got == free  # none lost, none twice (a set of claims, one per labeler)
    assert len(q.cursor.names) < len(names) // 2  # the saved ones were dropped from the lap
    assert q.cursor.left() == len(free)  # unlabelled, though claimed


def test_a_freed_crop_saved_since_leaves_the_freed_queue(local_store: LocalStore) -> None:
    for n in ("a.jpg", "b.jpg"):
        local_store.put(image_key(n), b"x")
    q = ClaimQueue(local_store)
    c = q.next("lara")
    assert c is not None
    q.release(c.name, c, skipped=True)  # freed for others...
    q.saved(c.name)  # ...and saved through another process since
    other = q.next("lena")
    assert other is not None and other.name != c.name
    assert c.name not in q._freed
