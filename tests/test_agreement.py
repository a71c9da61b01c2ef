"""Gold crops, overlap crops and the agreement figures, against cases worked out by hand."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from pipeline_data import annotation, put_crop
from test_review import User

from app import create_app
from app.auth import add_user
from cli import main
from conedata import agreement, synth
from conedata.labels import gold, overlap
from conedata.layout import (
    annotation_key,
    gold_answer_key,
    gold_key,
    image_key,
    prediction_key,
    second_key,
)
from conedata.schema import SMALL_CONE_HEIGHTS, parse_annotation
from conedata.storage import LocalStore


def moved(crop: synth.SynthCrop, shifts: dict[int, tuple[float, float]]) -> dict[str, Any]:
    body = annotation(crop)
    for i, (dx, dy) in shifts.items():
        body["keypoints"][i] = [body["keypoints"][i][0] + dx, body["keypoints"][i][1] + dy]
    return {k: body[k] for k in ("status", "keypoints", "visibility", "color")}


@pytest.fixture
def crops(local_store: LocalStore) -> list[synth.SynthCrop]:
    out = list(synth.generate(4, seed=5))
    for c in out[:3]:
        put_crop(local_store, c, labeler="ana", revision=1)
    local_store.put(image_key(out[3].name), out[3].data)
    return out


def hand_height(crop: synth.SynthCrop) -> float:
    pts = annotation(crop)["keypoints"]
    base, _, top = SMALL_CONE_HEIGHTS
    return ((pts[0][1] + pts[5][1]) / 2 - (pts[2][1] + pts[3][1]) / 2) / (top - base)


def test_gold_error_and_overlap_disagreement_by_hand(local_store, crops, tmp_path) -> None:
    g, o = crops[0], crops[1]
    truth = dict(annotation(g), labeler="synth")
    src = tmp_path / "gold.jsonl"
    src.write_text(json.dumps(truth) + "\n")
    assert gold.add(local_store, from_file=src).added == [g.name]
    size = (g.width, g.height)
    gold.record_answer(local_store, g.name, moved(g, {0: (3.0, 4.0)}), labeler="cleo", size=size)
    gold.record_answer(local_store, g.name, moved(g, dict.fromkeys(range(6), (0.0, 1.0))),
                       labeler="ben", size=size)
    overlap.record_second(local_store, o.name, moved(o, {2: (1.0, 0.0), 4: (0.0, -2.0)}),
                          labeler="ben", size=(o.width, o.height))
    rep = agreement.report(local_store, threshold=3.0)

    # ana labelled the gold crop exactly (her annotation is the demo's truth): 0 everywhere.
    assert rep["gold"]["ana"]["mean_px"]["all"] == 0.0
    cleo = rep["gold"]["cleo"]
    assert cleo["crops"] == 1 and cleo["mean_px"]["base_left"] == 5.0
    assert cleo["mean_px"]["base_right"] == 0.0 and cleo["mean_px"]["all"] == pytest.approx(5 / 6, abs=1e-4)
    assert cleo["mean_norm"]["base_left"] == pytest.approx(5 / hand_height(g), abs=1e-4)
    assert cleo["over"] == 1.0 and cleo["over_crops"] == [g.name]
    ben = rep["gold"]["ben"]
    assert all(v == pytest.approx(1.0) for v in ben["mean_px"].values()) and ben["over"] == 0.0
    for who in ("ana", "ben"):  # the one overlap crop counts for both labelers
        f = rep["overlap"][who]
        assert f["crops"] == 1 and f["mean_px"]["stripe_top_left"] == 1.0
        assert f["mean_px"]["stripe_bottom_right"] == 2.0 and f["mean_px"]["all"] == 0.5
        assert f["over"] == 0.0
    assert rep["gold_crops"] == 1 and rep["overlap_crops"] == 1
    text = agreement.table(rep)
    assert "cleo" in text and "100.0%" in text and " 5.00 " in text
    # The gold label and the crop's annotation are untouched by the answers.
    assert parse_annotation(local_store.get(gold_key(g.name))[0]).labeler == "synth"
    assert parse_annotation(local_store.get(annotation_key(o.name))[0]).labeler == "ana"


def test_overlap_set_is_stable_and_of_the_asked_size() -> None:
    names = [f"crop_{i:05d}.jpg" for i in range(4000)]
    chosen = [n for n in names if overlap.in_overlap(n, 0.1)]
    assert 0.08 < len(chosen) / len(names) < 0.12
    more = names + [f"new_{i}.jpg" for i in range(500)]  # crops added later change nothing
    assert [n for n in more[:4000] if overlap.in_overlap(n, 0.1)] == chosen
    assert not any(overlap.in_overlap(n, 0.0) for n in names[:100])
    assert all(overlap.in_overlap(n, 1.0) for n in names[:100])


@pytest.fixture
def users(tmp_path: Path) -> Path:
    path = tmp_path / "users.json"
    for name, role in (("ana", "labeler"), ("lena", "labeler"), ("rita", "reviewer")):
        add_user(path, name, f"{name}-password", role)
    return path


def app_for(store: LocalStore, users: Path, **config: Any) -> Any:
    return create_app({"TESTING": True, "STORE": store, "USERS_FILE": str(users),
                       "SECRET_KEY": "test-secret-key-0123456789abcdef", **config})


def test_gold_crops_are_served_unannounced_and_answers_kept_apart(local_store, crops, users) -> None:
    g = crops[0]
    local_store.put(gold_key(g.name), parse_annotation(annotation(g)).to_json())
    before = {k: local_store.get(k)[0] for k in (gold_key(g.name), annotation_key(g.name))}
    lena = User(app_for(local_store, users, GOLD_RATE=1.0), "lena")
    got = lena.next()
    assert got.status_code == 200 and got.json["image"] == image_key(g.name)
    assert set(got.json) == {"color", "image", "url", "width", "height", "claim_expires_at"}
    r = lena.put(image_key(g.name), moved(g, {1: (0.0, 2.0)}), **{"If-None-Match": "*"})
    assert r.status_code == 201, r.json
    answer = parse_annotation(local_store.get(gold_answer_key(g.name, "lena"))[0])
    assert answer.labeler == "lena" and answer.keypoints[1][1] == pytest.approx(
        annotation(g)["keypoints"][1][1] + 2.0)
    assert {k: local_store.get(k)[0] for k in before} == before
    assert lena.next().json["image"] == image_key(crops[3].name)  # answered: no second time
    rita = User(app_for(local_store, users), "rita")
    figures = rita.c.get("/api/agreement").json
    assert figures["gold"]["lena"]["mean_px"]["stripe_bottom_left"] == 2.0


def test_overlap_crops_get_a_blind_second_labeling(local_store, crops, users) -> None:
    app = app_for(local_store, users, OVERLAP=1.0, GOLD_RATE=0.0)
    lena = User(app, "lena")
    first = {c.name: local_store.get(annotation_key(c.name))[0] for c in crops[:3]}
    got = lena.next()
    name = got.json["image"].split("/", 1)[1]
    assert name in first and "annotation" not in got.json and "etag" not in got.json
    r = lena.put(got.json["image"], moved(crops[0], {}), **{"If-None-Match": "*"})
    assert r.status_code == 201, r.json
    assert parse_annotation(local_store.get(second_key(name))[0]).labeler == "lena"
    assert {c.name: local_store.get(annotation_key(c.name))[0] for c in crops[:3]} == first
    again = lena.put(got.json["image"], moved(crops[0], {0: (1.0, 0.0)}), **{"If-None-Match": "*"})
    assert again.status_code == 412  # one second labeling per crop
    retry = lena.put(got.json["image"], moved(crops[0], {}), **{"If-None-Match": "*"})
    assert retry.status_code == 201 and retry.headers["ETag"] == r.headers["ETag"]  # its answer lost
    ana = User(app, "ana")  # her own crops are never handed to her for a second labeling
    assert ana.next().json["image"] == image_key(crops[3].name)
    assert lena.next().json["image"] not in (got.json["image"], image_key(crops[3].name))


def test_gold_add_cli(tmp_path: Path) -> None:
    store = LocalStore(tmp_path / "s")
    crops = list(synth.generate(3, seed=2))
    for c in crops:
        put_crop(store, c)
    accepted = dict(annotation(crops[0]), review={"state": "accepted", "by": "rita",
                                                  "at": "2026-01-01T00:00:00Z", "note": None})
    store.put(annotation_key(crops[0].name), parse_annotation(accepted).to_json())
    runner = CliRunner()
    res = runner.invoke(main, ["gold", "add", "--store", str(tmp_path / "s"), "--from-accepted"])
    assert res.exit_code == 0 and "1 gold crops added" in res.output, res.output
    names = tmp_path / "names.txt"
    names.write_text(f"{crops[1].name}\ncone_img/{crops[0].name}\nmissing.jpg\n")
    res = runner.invoke(main, ["gold", "add", "--store", str(tmp_path / "s"), "--from", str(names)])
    assert res.exit_code == 0, res.output
    assert "1 gold crops added, 1 already gold, 1 left out" in res.output
    assert "missing.jpg: no annotation" in res.output
    assert sorted(gold.gold_names(store)) == sorted(c.name for c in crops[:2])
    empty = tmp_path / "empty.txt"
    empty.write_text("\n")
    for args in (["--from-accepted", "--from", str(names)], [], ["--from", str(empty)]):
        res = runner.invoke(main, ["gold", "add", "--store", str(tmp_path / "s"), *args])
        assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1, res.output


def test_review_filters_for_disagreement_and_model(local_store, crops, users) -> None:
    a, b, c = crops[0], crops[1], crops[2]
    overlap.record_second(local_store, a.name, moved(a, {2: (4.0, 0.0)}), labeler="lena",
                          size=(a.width, a.height))
    overlap.record_second(local_store, b.name, moved(b, {2: (1.0, 0.0)}), labeler="lena",
                          size=(b.width, b.height))
    guess = moved(c, {5: (0.0, 3.5)})["keypoints"]
    local_store.put(prediction_key(c.name), json.dumps({"keypoints": guess}).encode())
    rita = User(app_for(local_store, users), "rita")

    def listed(q: str) -> Any:
        r = rita.c.get(f"/api/annotations?{q}")
        assert r.status_code == 200, r.json
        return r.json

    got = listed("disagreement=1")
    assert [i["name"] for i in got["items"]] == [a.name]
    assert got["items"][0]["disagreement_px"] == pytest.approx(4.0) and got["has_predictions"]
    assert {i["name"] for i in listed("disagreement=0")["items"]} == {b.name, c.name}
    model = listed("model=1")["items"]
    assert [i["name"] for i in model] == [c.name] and model[0]["model_px"] == pytest.approx(3.5)
    r = rita.c.get("/api/annotations?model=maybe")
    assert r.status_code == 400 and "model must be 1 or 0" in r.json["message"]
