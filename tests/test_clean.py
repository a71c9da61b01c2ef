"""`conedata clean`: rules, a dry run that changes no byte, conditional actions undone by restore."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner
from pipeline_data import annotation, put_crop

from cli import main
from conedata import clean, synth
from conedata.labels import gold, history, overlap
from conedata.layout import annotation_key, gold_key, image_key, prediction_key
from conedata.schema import parse_annotation
from conedata.storage import LocalStore, Store


def every_byte(store: Store) -> dict[str, bytes]:
    return {k: store.get(k)[0] for k in store.list("")}


@pytest.fixture
def crops(store: Store) -> list[synth.SynthCrop]:
    """Six crops: 0 ana (swapped points), 1 ana (twice labelled, 4 px apart), 2 ben (a model
    disagrees), 3 ben (the same image as 2), 4 ben (gold), 5 cleo (saved in 2027)."""
    out = list(synth.generate(6, seed=3))
    swapped = annotation(out[0])["keypoints"][::-1]
    put_crop(store, out[0], labeler="ana", keypoints=swapped)
    put_crop(store, out[1], labeler="ana")
    put_crop(store, out[2], labeler="ben")
    store.put(image_key(out[3].name), out[2].data)
    store.put(annotation_key(out[3].name), parse_annotation(
        dict(annotation(out[2]), image=image_key(out[3].name), labeler="ben")).to_json())
    put_crop(store, out[4], labeler="ben")
    put_crop(store, out[5], labeler="cleo", updated_at="2027-01-02T00:00:00Z")
    second = annotation(out[1])
    second["keypoints"][3] = [second["keypoints"][3][0] + 4.0, second["keypoints"][3][1]]
    overlap.record_second(store, out[1].name, second, labeler="ben", size=(out[1].width, out[1].height))
    guess = annotation(out[2])["keypoints"]
    guess[0] = [guess[0][0], guess[0][1] - 6.0]
    store.put(prediction_key(out[2].name), json.dumps({"keypoints": guess}).encode())
    truth = dict(annotation(out[4]), labeler="synth")
    truth["keypoints"] = [[x + 2.0, y] for x, y in truth["keypoints"]]  # ben is 2 px off gold
    store.put(gold_key(out[4].name), parse_annotation(truth).to_json())
    return out


def names(result: clean.Result) -> list[str]:
    return sorted(i.name for i in result.items)


@pytest.mark.parametrize("rules, want", [
    (["geometry"], [0]), (["overlap:3"], [1]), (["overlap:5"], []), (["model:5"], [2]),
    (["model:7"], []), (["duplicate"], [3]), (["gold:1.5"], [2, 3, 4]), (["gold:2.5"], []),
    (["labeler:ana"], [0, 1]), (["since:2027-01-01"], [5]), (["labeler:ben", "duplicate"], [3]),
])
def test_each_rule_and_their_combination(store, crops, rules, want) -> None:
    got = clean.clean(store, rules)
    assert names(got) == sorted(crops[i].name for i in want), [i.why for i in got.items]


def test_a_dry_run_changes_no_byte(store, crops) -> None:
    before = every_byte(store)
    got = clean.clean(store, ["labeler:ben"])
    assert len(got.items) == 3 and got.action is None
    assert "dry run: 3 of 6 annotations match labeler:ben; nothing was written" in got.table()
    assert every_byte(store) == before


@pytest.mark.parametrize("action, reason", [("requeue", None), ("reject", "blurry"), ("accept", None)])
def test_actions_are_undone_by_restore(store, crops, action, reason) -> None:
    before = every_byte(store)
    got = clean.clean(store, ["labeler:ana"], action, reason=reason)
    assert [i.done for i in got.items] == [{"requeue": "returned", "reject": "rejected",
                                            "accept": "accepted"}[action]] * 2
    now = parse_annotation(store.get(annotation_key(crops[0].name))[0])
    assert now.labeler == "ana" and now.revision == 2
    if action == "requeue":
        assert now.review.state == "returned" and "labeler: ana" in now.review.note
    elif action == "reject":
        assert now.status == "rejected" and now.reject_reason == "blurry" and now.edited_by
    else:
        assert now.review.state == "accepted"
    for c in crops[:2]:
        history.restore(store, c.name)
        back = parse_annotation(store.get(annotation_key(c.name))[0])
        old = parse_annotation(before[annotation_key(c.name)])
        assert back.model_dump(exclude={"revision"}) == old.model_dump(exclude={"revision"})


def test_a_save_between_read_and_write_wins(local_store: LocalStore) -> None:
    crops = list(synth.generate(2, seed=4))
    for c in crops:
        put_crop(local_store, c, labeler="ana")
    key = annotation_key(crops[0].name)
    saved = parse_annotation(annotation(crops[0], labeler="ana", revision=2)).to_json()
    real_get = local_store.get
    reads: list[str] = []

    def get(k: str) -> tuple[bytes, str]:
        got = real_get(k)
        if k == key:
            reads.append(k)
            if len(reads) == 2:  # clean's look just before its write: the labeler saves now
                local_store.put(k, saved)
        return got

    local_store.get = get  # type: ignore[method-assign]
    got = clean.clean(local_store, ["labeler:ana"], "accept")
    done = {i.name: i.done for i in got.items}
    assert done[crops[0].name].startswith("skipped") and done[crops[1].name] == "accepted"
    assert real_get(key)[0] == saved  # the labeler's save stands
    assert "1 skipped (changed since read)" in got.table()


def test_cli_dry_run_json_and_clear_errors(tmp_path: Path) -> None:
    store = LocalStore(tmp_path / "s")
    for c in synth.generate(3, seed=6):
        put_crop(store, c, labeler="ana")
    runner = CliRunner()
    out = tmp_path / "found.json"
    res = runner.invoke(main, ["clean", "--store", str(tmp_path / "s"), "--rule", "labeler:ana",
                               "--json", str(out)])
    assert res.exit_code == 0 and "dry run: 3 of 3" in res.output, res.output
    data = json.loads(out.read_text())
    assert data["dry_run"] and data["matched"] == 3 and data["items"][0]["labeler"] == "ana"
    for args, words in ((["--rule", "nope"], "unknown rule"), (["--rule", "gold:x"], "number of px"),
                        (["--rule", "since:yesterday"], "not an ISO date"),
                        (["--reject", "smudged"], "--reject needs one of"),
                        (["--accept", "--requeue"], "at most one")):
        res = runner.invoke(main, ["clean", "--store", str(tmp_path / "s"), *args])
        assert res.exit_code == 2 and words in res.output, res.output
        assert len(res.output.strip().splitlines()) == 1
    res = runner.invoke(main, ["clean", "--store", str(tmp_path / "missing")])
    assert res.exit_code == 2 and "does not exist" in res.output
    assert gold.gold_names(store) == []  # clean never writes gold
