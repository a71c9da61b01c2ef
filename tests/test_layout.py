"""The store layout: keys of each object, and no module spelling a prefix out itself."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from conedata import layout

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("name", ["amz_1.jpg", "cone_img/amz_1.jpg"])
def test_keys(name: str) -> None:
    assert layout.annotation_key(name) == "annotations/amz_1.jpg.json"
    assert layout.image_key(name) == "cone_img/amz_1.jpg"
    assert layout.crop_info_key(name) == "crops/amz_1.jpg.json"
    assert layout.claim_key(name) == "claims/amz_1.jpg.json"
    assert layout.prediction_key(name) == "predictions/amz_1.jpg.json"
    assert layout.second_key(name) == "second/amz_1.jpg.json"
    assert layout.gold_key(name) == "gold/amz_1.jpg.json"
    assert layout.history_prefix(name) == "history/amz_1.jpg/"


@pytest.mark.parametrize(("key", "name"), [
    ("annotations/a.jpg.json", "a.jpg"),
    ("annotations/a.jpg", None),
    ("annotations/sub/a.jpg.json", None),
    ("annotations/.json", None),
    ("crops/a.jpg.json", None),
])
def test_annotation_name(key: str, name: str | None) -> None:
    assert layout.annotation_name(key) == name


def test_image_name_round_trips() -> None:
    assert layout.image_name(layout.image_key("x.png")) == "x.png"


def test_prefixes_are_distinct_folders() -> None:
    assert len(set(layout.PREFIXES)) == len(layout.PREFIXES)
    assert all(p.endswith("/") and p.count("/") == 1 for p in layout.PREFIXES)
    assert set(layout.APP_STATE) | set(layout.DATA_PREFIXES) <= set(layout.PREFIXES)


def test_no_module_spells_a_prefix_out() -> None:
    """A prefix in a string literal anywhere but layout.py is a second owner of the layout."""
    names = "|".join(re.escape(p) for p in layout.PREFIXES)
    literal = re.compile(rf"""[fbr]?["']({names})""")
    offenders = [f"{path.relative_to(ROOT)}:{i}"
                 for folder in ("conedata", "app") for path in sorted((ROOT / folder).rglob("*.py"))
                 if path.name != "layout.py"
                 for i, line in enumerate(path.read_text().splitlines(), 1) if literal.search(line)]
    offenders += [f"cli.py:{i}" for i, line in enumerate((ROOT / "cli.py").read_text().splitlines(), 1)
                  if literal.search(line)]
    assert offenders == []
