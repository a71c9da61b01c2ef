"""Hash splits are grouped, stable under additions and deletions, and near the asked ratios."""

from __future__ import annotations

import random

import pytest
from hypothesis import given
from hypothesis import strategies as st

from conedata import split
from conedata.build import BuildConfig, BuildError


def crops(n: int, seed: int = 0) -> list[tuple[str, str]]:
    """(name, source) with two to four crops per frame."""
    rng = random.Random(seed)
    out, frame = [], 0
    while len(out) < n:
        for i in range(rng.randint(2, 4)):
            out.append((f"f{seed}_{frame:05d}_{i}.jpg", f"f{seed}_{frame:05d}"))
        frame += 1
    return out[:n]


def assign_all(items: list[tuple[str, str]], salt: str = "s") -> dict[str, str]:
    return {n: split.assign(split.group_of(n, src), salt) for n, src in items}


def test_groups_never_straddle_splits() -> None:
    items = crops(3000)
    got = assign_all(items)
    by_group: dict[str, set[str]] = {}
    for name, src in items:
        by_group.setdefault(src, set()).add(got[name])
    assert all(len(s) == 1 for s in by_group.values())


def test_adding_ten_percent_moves_no_old_crop() -> None:
    old = crops(2000)
    new = old + crops(200, seed=1)
    before, after = assign_all(old), assign_all(new)
    assert all(after[n] == s for n, s in before.items())
    assert {after[n] for n, _ in crops(200, seed=1)} == set(split.SPLITS)


def test_deleting_one_moves_no_other() -> None:
    items = crops(2000)
    before = assign_all(items)
    after = assign_all(items[:1000] + items[1001:])
    assert all(after[n] == before[n] for n in after)
    assert len(after) == len(before) - 1


def test_realised_ratios_are_near_the_asked_ones() -> None:
    items = [(f"c{i}.jpg", f"frame{i}") for i in range(20000)]
    r = split.realised(assign_all(items).values())
    assert abs(r["train"]["fraction"] - 0.7) < 0.02
    assert abs(r["val"]["fraction"] - 0.2) < 0.02
    assert abs(r["test"]["fraction"] - 0.1) < 0.02
    assert sum(v["count"] for v in r.values()) == 20000


def test_salt_changes_the_split() -> None:
    items = [(f"c{i}.jpg", f"frame{i}") for i in range(500)]
    assert assign_all(items, "a") != assign_all(items, "b")


def test_crop_without_source_is_its_own_group() -> None:
    assert split.group_of("a.jpg", None) == "a.jpg"
    assert split.group_of("a.jpg", "") == "a.jpg"
    assert split.group_of("a.jpg", "frame") == "frame"


def test_bucket_is_the_documented_formula() -> None:
    import hashlib

    d = hashlib.sha256(b"conedata-v1:amz_00412").digest()
    assert split.bucket("amz_00412") == int.from_bytes(d[:8], "big") % 100


@given(st.integers(0, 100), st.integers(0, 100))
def test_buckets_cover_the_ratios(train, val) -> None:
    if train + val > 100:
        return
    ratios = (train, val, 100 - train - val)
    got = [split.split_of_bucket(b, ratios) for b in range(100)]
    assert [got.count(s) for s in split.SPLITS] == list(ratios)


@pytest.mark.parametrize("bad", ["70,20", "70,20,20", "a,b,c", "-10,100,10"])
def test_bad_ratios_are_refused(bad) -> None:
    """What --split takes is the build's to check (BuildConfig), one line each."""
    with pytest.raises(BuildError, match="split"):
        BuildConfig.load(None, split=bad)
