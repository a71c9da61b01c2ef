"""Gold and overlap crops stay blind through the real app: a labeler sees and corrects her own
labeling only (conedata.labels.blind), agreement figures of others go to reviewers; and what a save keeps
from before (a model draft's record through a reviewer's edit, the source of crops/)
(issue 24 items 7, 12, 18)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from api_users import User, team_app
from pipeline_data import annotation, put_crop

from conedata import layout, synth
from conedata.labels import overlap
from conedata.layout import annotation_key, gold_answer_key, gold_key, image_key, second_key
from conedata.schema import parse_annotation
from conedata.storage import LocalStore

FRACTION = 0.5
CREATE = {"If-None-Match": "*"}


def body(crop: synth.SynthCrop, dy: float = 0.0, **more: Any) -> dict[str, Any]:
    """A labeler's save of `crop`: its true points, moved down by `dy` px."""
    a = annotation(crop)
    return {"status": "labeled", "keypoints": [[x, y + dy] for x, y in a["keypoints"]],
            "visibility": a["visibility"], "color": a["color"], **more}


def stored(store: LocalStore, key: str) -> Any:
    return parse_annotation(store.get(key)[0])


@pytest.fixture
def cones(local_store: LocalStore) -> dict[str, synth.SynthCrop]:
    """A gold crop (labelled by `gilda`, its label the gold one), two overlap crops labelled by
    lara, and a plain crop of hers."""
    made = list(synth.generate(12, seed=3))
    inside = [c for c in made if overlap.in_overlap(c.name, FRACTION)]
    outside = [c for c in made if not overlap.in_overlap(c.name, FRACTION)]
    assert len(inside) >= 2 and len(outside) >= 2
    out = {"gold": outside[0], "overlap": inside[0], "overlap2": inside[1], "plain": outside[1]}
    put_crop(local_store, out["gold"], labeler="gilda")
    local_store.put(gold_key(out["gold"].name), local_store.get(annotation_key(out["gold"].name))[0])
    for c in (out["overlap"], out["overlap2"], out["plain"]):
        put_crop(local_store, c, labeler="lara")
    return out


@pytest.fixture
def app(local_store: LocalStore, tmp_path: Path, cones: Any) -> Any:
    return team_app(local_store, tmp_path, OVERLAP=FRACTION, GOLD_RATE=0.0)


def test_a_labeler_sees_and_corrects_her_own_gold_answer(local_store, cones, app) -> None:
    g = cones["gold"]
    img = image_key(g.name)
    untouched = {k: local_store.get(k)[0] for k in (gold_key(g.name), annotation_key(g.name))}
    lena, lara, rita = User(app, "lena"), User(app, "lara"), User(app, "rita")
    assert lena.put(img, body(g, 2.0), **CREATE).status_code == 201  # her answer, unannounced
    # Back on it: her answer, with its ETag, not the gold label by gilda.
    got = lena.get(img)
    assert got.status_code == 200 and got.json["labeler"] == "lena", got.json
    assert got.json["keypoints"][0][1] == pytest.approx(annotation(g)["keypoints"][0][1] + 2.0)
    assert "gilda" not in got.get_data(as_text=True)
    etag = got.headers["ETag"]
    fixed = lena.put(img, body(g, 0.5), **{"If-Match": etag})
    assert fixed.status_code == 200, fixed.json
    answer = stored(local_store, gold_answer_key(g.name, "lena"))
    assert answer.revision == 2 and answer.labeler == "lena"
    assert answer.keypoints[0][1] == pytest.approx(annotation(g)["keypoints"][0][1] + 0.5)
    first = layout.kept_labeling_key(g.name, "gold-answers/lena", 1)
    assert stored(local_store, first).keypoints[0][1] == got.json["keypoints"][0][1]  # kept
    assert {k: local_store.get(k)[0] for k in untouched} == untouched
    # The same correction sent again (its answer lost) is that save, not a conflict.
    again = lena.put(img, body(g, 0.5), **{"If-Match": etag})
    assert again.status_code == 200 and again.headers["ETag"] == fixed.headers["ETag"]
    stale = lena.put(img, body(g, 1.0), **{"If-Match": etag})
    assert stale.status_code == 412 and stale.json["current"]["labeler"] == "lena"
    assert stale.json["etag"] == fixed.headers["ETag"].strip('"')
    # Another labeler gets nothing: as for a crop nobody labelled. A reviewer sees the crop's.
    blind = lara.get(img)
    assert blind.status_code == 404 and "gilda" not in blind.get_data(as_text=True)
    conflict = lara.put(img, body(g), **{"If-Match": '"0123456789abcdef"'})
    assert conflict.status_code == 412 and conflict.json["current"] is None
    assert rita.get(img).json["labeler"] == "gilda"
    listed = {i["name"] for i in lara.c.get("/api/annotations").json["items"]}
    assert g.name not in listed and cones["plain"].name in listed


def test_a_second_labeler_corrects_her_second_labeling(local_store, cones, app) -> None:
    o, o2 = cones["overlap"], cones["overlap2"]
    img = image_key(o.name)
    first = local_store.get(annotation_key(o.name))[0]
    lena, lara, rita = User(app, "lena"), User(app, "lara"), User(app, "rita")
    # Before her second labeling she is not shown the first one (lara's).
    assert lena.get(img).status_code == 404
    assert lena.put(img, body(o, 1.0), **CREATE).status_code == 201
    got = lena.get(img)
    assert got.status_code == 200 and got.json["labeler"] == "lena"
    fixed = lena.put(img, body(o, 0.25), **{"If-Match": got.headers["ETag"]})
    assert fixed.status_code == 200, fixed.json
    second = stored(local_store, second_key(o.name))
    assert second.labeler == "lena" and second.revision == 2
    assert second.keypoints[2][1] == pytest.approx(annotation(o)["keypoints"][2][1] + 0.25)
    assert local_store.get(layout.kept_labeling_key(o.name, "second", 1))[0]
    assert local_store.get(annotation_key(o.name))[0] == first  # the first labeling stays lara's
    assert lara.get(img).json["labeler"] == "lara" and rita.get(img).json["labeler"] == "lara"
    # A reviewer's own second labeling is hers on Back (?mine=1); plainly, the crop's.
    rita.put(image_key(o2.name), body(o2, 1.5), **CREATE)
    assert rita.c.get(f"/api/annotations/{image_key(o2.name)}?mine=1").json["labeler"] == "rita"
    assert rita.get(image_key(o2.name)).json["labeler"] == "lara"
    assert lena.get(image_key(o2.name)).status_code == 404
    items = lena.c.get("/api/annotations").json["items"]
    assert not {o.name, o2.name} & {i["name"] for i in items}
    assert all(i["disagreement_px"] is None for i in items)


def test_agreement_figures_of_others_go_to_reviewers(local_store, cones, app) -> None:
    g, o = cones["gold"], cones["overlap"]
    lena, lara, rita = User(app, "lena"), User(app, "lara"), User(app, "rita")
    lena.put(image_key(g.name), body(g, 4.0), **CREATE)  # 4 px off at every point: over 3 px
    lara.put(image_key(g.name), body(g, 1.0), **CREATE)
    lena.put(image_key(o.name), body(o, 1.0), **CREATE)
    everything = rita.c.get("/api/agreement").json
    assert set(everything["gold"]) == {"lena", "lara"} and everything["gold_crops"] == 1
    assert everything["gold"]["lena"]["over_crops"] == [g.name]
    hers = lena.c.get("/api/agreement").json
    assert set(hers["gold"]) == {"lena"} and set(hers["overlap"]) == {"lena"}
    assert hers["gold"]["lena"]["mean_px"]["all"] == pytest.approx(4.0)
    assert hers["gold"]["lena"]["over"] == 1.0 and hers["gold"]["lena"]["over_crops"] == []
    assert g.name not in json.dumps(hers) and o.name not in json.dumps(hers)
    assert set(lara.c.get("/api/agreement").json["gold"]) == {"lara"}


def test_a_reviewers_edit_keeps_the_model_draft_record(local_store, cones, app) -> None:
    p = cones["plain"]
    img = image_key(p.name)
    local_store.delete(annotation_key(p.name))
    lara, rita = User(app, "lara"), User(app, "rita")
    draft = {"model": "unet-test", "accepted": "corrected", "corrections_px": [1.0] * 6,
             "mean_correction_px": 1.0}
    saved = lara.put(img, body(p, prelabel=draft), **CREATE)
    assert saved.status_code == 201, saved.json
    before = rita.c.get("/api/progress").json["prelabels"]
    assert before["corrected"] == 1
    edit = rita.put(img, body(p, 0.5), **{"If-Match": saved.headers["ETag"]})
    assert edit.status_code == 200, edit.json
    ann = stored(local_store, annotation_key(p.name))
    assert ann.edited_by == "rita" and ann.prelabel is not None
    assert ann.prelabel.model_dump(mode="json") == draft
    assert rita.c.get("/api/progress").json["prelabels"] == before


def test_a_save_takes_the_source_from_crops_as_the_build_does(local_store, cones, app) -> None:
    p, o2 = cones["plain"], cones["overlap2"]
    lara = User(app, "lara")
    local_store.delete(annotation_key(p.name))
    local_store.delete(annotation_key(o2.name))
    # The app has looked at crops/ (empty) before the record of a crop is written.
    assert lara.put(image_key(o2.name), body(o2), **CREATE).status_code == 201
    assert stored(local_store, annotation_key(o2.name)).source is None
    local_store.put(layout.crop_info_key(p.name), json.dumps({"source": "frame_0042"}).encode())
    got = lara.put(image_key(p.name), body(p, source=None), **CREATE)
    assert got.status_code == 201, got.json
    assert got.json["annotation"]["source"] == "frame_0042"
    assert stored(local_store, annotation_key(p.name)).source == "frame_0042"
