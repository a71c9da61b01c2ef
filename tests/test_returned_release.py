"""Review states reach the release, and `clean` acts once (issue 24, items 14 and 15), through
the real commands: a returned label is not released until it is fixed (unless
`--include-returned`), `--reviewed-only` releases accepted labels only, the datacard counts the
states; `clean --requeue` run again (or after a kill) leaves what it returned alone."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from click.testing import CliRunner
from pipeline_data import annotation, put_crop

from cli import main
from conedata import clean, synth
from conedata.labels.saving import Precondition, save_annotation
from conedata.layout import annotation_key
from conedata.storage import LocalStore

BUILD = ["--size", "32", "--formats", "native", "--workers", "1"]


@pytest.fixture
def crops(tmp_path: Path) -> list[synth.SynthCrop]:
    """Eight labelled crops: 0-2 ana (0 with its points swapped left for right), 3-5 ben,
    6-7 cleo."""
    store = LocalStore(tmp_path / "s")
    out = list(synth.generate(8, seed=4))
    for i, c in enumerate(out):
        who = "ana" if i < 3 else "ben" if i < 6 else "cleo"
        extra = {"keypoints": annotation(c)["keypoints"][::-1]} if i == 0 else {}
        put_crop(store, c, labeler=who, **extra)
    return out


def run(*args: str) -> str:
    res = CliRunner().invoke(main, list(args))
    assert res.exit_code == 0, res.output
    return res.output


def released(release: Path) -> set[str]:
    with open(release / "inputs.csv", newline="") as f:
        return {r["crop"] for r in csv.DictReader(f)}


def readme(release: Path) -> str:
    return " ".join((release / "README.md").read_text().split())


def every_byte(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*")
            if p.is_file() and not p.relative_to(root).parts[0].startswith(".")}


def test_returned_labels_wait_for_their_fix(crops: list[synth.SynthCrop], tmp_path: Path) -> None:
    s, names = str(tmp_path / "s"), [c.name for c in crops]
    run("build", "--store", s, "--out", str(tmp_path / "r0"), *BUILD)
    assert released(tmp_path / "r0") == set(names)
    assert "Review: of the 8 crops released, 0 were accepted by a reviewer, 8 not reviewed; " \
           "no returned label was left out." in readme(tmp_path / "r0")

    run("clean", "--store", s, "--rule", "labeler:ana", "--requeue")
    out = run("build", "--store", s, "--out", str(tmp_path / "r1"), *BUILD)
    assert released(tmp_path / "r1") == set(names[3:])
    assert "left out by design: returned 3" in out
    rep = json.loads((tmp_path / "r1/validation.json").read_text())
    held = sorted(p["key"] for p in rep["problems"] if p["reason"] == "returned")
    assert held == sorted(annotation_key(n) for n in names[:3])
    assert "3 labels a reviewer (or `conedata clean`) returned are left out until they are " \
           "fixed" in readme(tmp_path / "r1")
    man = json.loads((tmp_path / "r1/manifest.json").read_text())
    assert man["reviews"] == {"released": {"none": 5}, "left_out": {"returned": 3}}

    run("build", "--store", s, "--out", str(tmp_path / "r2"), "--include-returned", *BUILD)
    assert released(tmp_path / "r2") == set(names)
    assert "3 returned by a reviewer and released unfixed (--include-returned)" \
        in readme(tmp_path / "r2")

    # cleo's labels accepted: --reviewed-only releases those two alone.
    run("clean", "--store", s, "--rule", "labeler:cleo", "--accept")
    out = run("build", "--store", s, "--out", str(tmp_path / "r3"), "--reviewed-only", *BUILD)
    assert released(tmp_path / "r3") == set(names[6:])
    assert "not_reviewed 3" in out and "returned 3" in out
    text = readme(tmp_path / "r3")
    assert "of the 2 crops released, 2 were accepted by a reviewer, 0 not reviewed" in text
    assert "built with --reviewed-only: 3 labels no reviewer accepted are left out" in text

    # ana fixes crop 0 (a labeler's save ends the return): it is released again.
    store = LocalStore(tmp_path / "s")
    etag = store.etag(annotation_key(names[0]))
    body = {k: annotation(crops[0])[k] for k in ("status", "keypoints", "visibility", "color")}
    save_annotation(store, names[0], body, labeler="ana", role="labeler",
                    precondition=Precondition(if_match=etag),
                    size=(crops[0].width, crops[0].height))
    run("build", "--store", s, "--out", str(tmp_path / "r4"), *BUILD)
    assert released(tmp_path / "r4") == {names[0], *names[3:]}


def test_build_refuses_both_review_flags(crops: list[synth.SynthCrop], tmp_path: Path) -> None:
    res = CliRunner().invoke(main, ["build", "--store", str(tmp_path / "s"), "--out",
                                    str(tmp_path / "r"), "--reviewed-only", "--include-returned"])
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1, res.output
    assert "--reviewed-only" in res.output


def test_requeue_again_leaves_what_it_returned_alone(crops: list[synth.SynthCrop],
                                                     tmp_path: Path) -> None:
    s, root = str(tmp_path / "s"), tmp_path / "s"
    out = run("clean", "--store", s, "--rule", "labeler:ana", "--requeue")
    assert "3 of 3 matching annotations returned to their labelers" in out
    first = every_byte(root)
    assert len([k for k in first if k.startswith("history/")]) == 3
    out = run("clean", "--store", s, "--rule", "labeler:ana", "--requeue")
    assert "0 of 3 matching annotations returned to their labelers, 3 left alone (already " \
           "returned to their labelers for these rules)" in out, out
    assert every_byte(root) == first  # no revision, no history file, no marker rewritten
    # Other rules are another reason to fix it: that crop is returned again, with their note.
    out = run("clean", "--store", s, "--rule", "geometry", "--rule", "labeler:ana", "--requeue")
    assert "1 of 1 matching annotations returned" in out, out
    body = json.loads((root / annotation_key(crops[0].name)).read_bytes())
    assert body["revision"] == 3 and body["review"]["note"].startswith(
        "conedata-clean (rules geometry, labeler:ana): geometry:")


def test_a_rerun_after_a_kill_finishes_the_rest(crops: list[synth.SynthCrop],
                                                tmp_path: Path) -> None:
    class DiesOnThirdWrite(LocalStore):
        writes = 0

        def put(self, key: str, data: bytes, **kw: object) -> str:
            if key.startswith("annotations/"):
                self.writes += 1
                if self.writes == 3:  # killed before its third annotation lands
                    raise KeyboardInterrupt
            return super().put(key, data, **kw)  # type: ignore[arg-type]

    store = LocalStore(tmp_path / "s")
    with pytest.raises(KeyboardInterrupt):
        clean.clean(DiesOnThirdWrite(tmp_path / "s"), ["labeler:ana"], "requeue", threads=1)
    _, items = clean.find(store, [clean.parse_rule("labeler:ana")])
    returned = [i for i in items if i.annotation.review is not None]
    assert len(returned) == 2
    revisions = {i.name: json.loads(store.get(annotation_key(i.name))[0])["revision"]
                 for i in items}
    out = run("clean", "--store", str(tmp_path / "s"), "--rule", "labeler:ana", "--requeue")
    assert "1 of 3 matching annotations returned to their labelers, 2 left alone" in out, out
    after = {i.name: json.loads(store.get(annotation_key(i.name))[0])["revision"] for i in items}
    assert after == {n: r + (i not in returned) for i in items for n, r in revisions.items()
                     if n == i.name}


def test_accept_and_reject_are_not_redone(crops: list[synth.SynthCrop], tmp_path: Path) -> None:
    s = str(tmp_path / "s")
    run("clean", "--store", s, "--rule", "labeler:ben", "--accept")
    run("clean", "--store", s, "--rule", "labeler:cleo", "--reject", "blurry")
    before = every_byte(tmp_path / "s")
    out = run("clean", "--store", s, "--rule", "labeler:ben", "--accept")
    assert "0 of 3 matching annotations accepted, 3 left alone (already accepted)" in out, out
    out = run("clean", "--store", s, "--rule", "labeler:cleo", "--reject", "blurry")
    assert "0 of 2 matching annotations rejected, 2 left alone" in out, out
    assert every_byte(tmp_path / "s") == before
