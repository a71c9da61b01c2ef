"""Stable grouped hash splits: a group's split depends only on (salt, group), never on the rest.

`bucket = int.from_bytes(sha256(f"{salt}:{group}").digest()[:8], "big") % 100`; buckets
[0, train) go to train, [train, train + val) to val, the rest to test. Adding crops never moves
an old one, deleting one moves no other, and all crops of one source frame (and every augmented
copy of them) share a split, because the split is assigned per group before augmentation.
"""

from __future__ import annotations

import hashlib
from collections import Counter
from collections.abc import Iterable, Sequence

SPLITS = ("train", "val", "test")
DEFAULT_RATIOS = (70, 20, 10)
DEFAULT_SALT = "conedata-v1"


def bucket(group: str, salt: str = DEFAULT_SALT) -> int:
    """The group's bucket in [0, 100)."""
    digest = hashlib.sha256(f"{salt}:{group}".encode()).digest()
    return int.from_bytes(digest[:8], "big") % 100


def split_of_bucket(b: int, ratios: Sequence[int] = DEFAULT_RATIOS) -> str:
    """The split a bucket falls into."""
    train, val, _ = ratios
    if b < train:
        return "train"
    if b < train + val:
        return "val"
    return "test"


def assign(group: str, salt: str = DEFAULT_SALT, ratios: Sequence[int] = DEFAULT_RATIOS) -> str:
    """The split of one group."""
    return split_of_bucket(bucket(group, salt), ratios)


def group_of(name: str, source: str | None) -> str:
    """The grouping key: the source frame, or the crop's own name when the frame is unknown."""
    return source if source else name


def realised(splits: Iterable[str]) -> dict[str, dict[str, float]]:
    """Counts and realised fractions per split."""
    counts = Counter(splits)
    total = sum(counts.values()) or 1
    return {s: {"count": counts.get(s, 0), "fraction": counts.get(s, 0) / total} for s in SPLITS}
