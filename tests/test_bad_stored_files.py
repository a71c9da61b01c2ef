"""One bad stored annotation file is that file's reported problem, never a crash (issue 16.3):
validate names it, build leaves it out and says so, review lists it flagged and shows it raw."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from pipeline_data import annotation, good_store
from test_api import Labeler, make_app

from cli import main
from conedata import synth
from conedata.bounded_json import load_json
from conedata.build import BuildConfig, build
from conedata.layout import annotation_key, image_key
from conedata.schema import SchemaError, parse_annotation
from conedata.storage import Store

BAD_NAME = "bad_file.jpg"


def bad_files() -> dict[str, bytes]:
    crop = next(iter(synth.generate(1, seed=41)))
    huge = "1" + "0" * 399

    def with_text(**changes: str) -> bytes:
        text = json.dumps(annotation(crop, **{k: f"@{k}@" for k in changes}))
        for k, v in changes.items():
            text = text.replace(f'"@{k}@"', v)
        return text.encode()

    return {
        "deeply_nested": b'{"keypoints": ' + b"[" * 100_000 + b"]" * 100_000 + b"}",
        "nested_past_the_schema": b'{"extra": ' + b"[" * 50 + b"]" * 50 + b"}",
        "huge_width": with_text(width=huge),
        "huge_coordinate": with_text(keypoints=f"[[{huge}, 1]" + ", [1, 1]" * 5 + "]"),
        "huge_revision": with_text(revision=huge),
        "seven_points": json.dumps(annotation(crop, keypoints=[[1, 1]] * 7)).encode(),
        "a_list": b"[1, 2, 3]",
        "not_utf8": b"\xff\xfe{\x00",
    }


@pytest.mark.parametrize("data", bad_files().values(), ids=list(bad_files()))
def test_the_schema_refuses_it_in_one_message(data: bytes) -> None:
    with pytest.raises(SchemaError) as e:
        parse_annotation(data)
    assert all(len(m) < 300 and "\n" not in m for m in e.value.messages)


def test_load_json_takes_what_an_annotation_needs() -> None:
    assert load_json(b'{"a": [[1, 2.5], [-123456789012345678, NaN]]}')["a"][1][0] == -123456789012345678
    with pytest.raises(ValueError, match="digits"):
        load_json(b"[1234567890123456789]")


def bad_store(store: Store, kind: str) -> None:
    good_store(store, 4)
    crop = next(iter(synth.generate(1, seed=41)))
    store.put(image_key(BAD_NAME), crop.data)
    store.put(annotation_key(BAD_NAME), bad_files()[kind])


@pytest.mark.parametrize("kind", list(bad_files()))
def test_validate_and_build_report_it(kind: str, tmp_path: Path, local_store: Store) -> None:
    bad_store(local_store, kind)
    r = CliRunner().invoke(main, ["validate", "--store", str(local_store.root), "--strict",
                                  "--json", str(tmp_path / "v.json")])
    assert r.exit_code == 1 and "Traceback" not in r.output, r.output
    problems = json.loads((tmp_path / "v.json").read_text())["problems"]
    assert [p["severity"] for p in problems if p["key"] == annotation_key(BAD_NAME)] == ["error"]
    summary = build(local_store, tmp_path / "rel", BuildConfig(size=32, formats=("native",)))
    assert summary is not None
    report = json.loads((tmp_path / "rel" / "validation.json").read_text())
    assert any(p["key"] == annotation_key(BAD_NAME) and p["severity"] == "error"
               for p in report["problems"])
    labels = (tmp_path / "rel" / "native" / "train" / "labels.csv").read_text()
    labels += (tmp_path / "rel" / "native" / "val" / "labels.csv").read_text()
    labels += (tmp_path / "rel" / "native" / "test" / "labels.csv").read_text()
    assert "bad_file" not in labels


@pytest.mark.parametrize("kind", list(bad_files()))
def test_review_lists_it_flagged(kind: str, local_store: Store) -> None:
    bad_store(local_store, kind)
    a = Labeler(make_app(local_store), "rev")
    r = a.c.get("/api/annotations?status=invalid")
    assert r.status_code == 200, r.data[:300]
    flagged: list[dict[str, Any]] = r.json["items"]
    assert [i["name"] for i in flagged] == [BAD_NAME] and flagged[0]["error"]
    assert flagged[0]["annotation"] is None
    r = a.c.get("/api/annotations")
    assert r.status_code == 200 and len(r.json["items"]) == 4
    r = a.c.get("/api/progress")
    assert r.status_code == 200, r.data[:300]
    one = a.c.get(f"/api/annotations/{image_key(BAD_NAME)}")
    assert one.status_code == 200 and one.json["invalid"]
    # Shown raw where it is JSON a reviewer can read; a file no parser should take is not.
    assert (one.json["raw"] is None) == (kind in ("deeply_nested", "nested_past_the_schema",
                                                  "huge_width", "huge_coordinate",
                                                  "huge_revision", "not_utf8"))


@pytest.mark.parametrize("kind", ["deeply_nested", "a_list", "not_utf8", "huge_width"])
def test_the_apps_own_records_survive_it(kind: str, local_store: Store) -> None:
    """A claim or a returned marker is the store's file too: a bad one protects nothing and
    marks nothing, it never raises (a deep one used to raise RecursionError)."""
    from app.claims.claim import Claim
    from conedata.labels import returns, second_due
    from conedata.layout import returned_key, second_due_key

    data = bad_files()[kind]
    assert Claim.parse(BAD_NAME, data, None).expires == 0.0
    local_store.put(returned_key(BAD_NAME), data)
    got = returns.read(local_store, BAD_NAME)
    assert got is not None and got.labeler is None
    local_store.put(second_due_key(BAD_NAME), data)
    due = second_due.read(local_store, BAD_NAME)
    assert due is not None and due.labeler is None
