"""Pre-labels on the label page (prelabel.js) in a real Chromium: accept with Enter, correct, clear."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from browser_fixtures import (
    LiveServer,
    click_image,
    crop_of,
    open_page,
    screen_point,
    wait_crop,
    wait_saved,
)

from conedata import synth
from conedata.layout import prediction_key
from conedata.schema import Prediction
from conedata.storage import LocalStore

pytestmark = pytest.mark.browser
SHOTS = Path("/tmp/shots/model")
OFFSET = (0.6, -0.4)  # the model's error on every point, in crop px


def _predict(st: LocalStore, cones: list[synth.SynthCrop]) -> dict[str, list[tuple[float, float]]]:
    out = {}
    for c in cones:
        pts = [(round(x + OFFSET[0], 3), round(y + OFFSET[1], 3)) for x, y in c.keypoints]
        pred = Prediction(image=c.name, width=c.width, height=c.height, keypoints=pts,
                          confidence=[0.9, 0.8, 0.95, 0.5, 0.9, 0.7], model="unet-w12-test")
        st.put(prediction_key(c.name), pred.to_json())
        out[f"cone_img/{c.name}"] = pts
    return out


def _wait_draft(page: Any) -> None:
    page.wait_for_function("() => window.__prelabel && window.__prelabel.prediction"
                           " && !window.__prelabel.adopted", timeout=10000)


def _shoot(page: Any, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / name))


@pytest.mark.parametrize("viewport", [(1366, 768), (820, 1180)], ids=["laptop", "tablet"])
def test_draft_style_and_enter_accepts(browser: Any, server: LiveServer, page_store: LocalStore,
                                       crops: list[synth.SynthCrop], viewport: tuple[int, int]):
    preds = _predict(page_store, crops)
    page = open_page(browser, server, width=viewport[0], height=viewport[1])
    image = wait_crop(page)
    _wait_draft(page)
    _shoot(page, f"prelabel-draft-{viewport[0]}x{viewport[1]}.png")
    # The draft: six dashed, unfilled rings on their own layer; no placed point on the page.
    style = page.evaluate("""() => {
        const rings = [...document.querySelectorAll('#draft-overlay circle.draft-ring')];
        const cs = rings.map((r) => getComputedStyle(r));
        return {n: rings.length, dash: cs.map((c) => c.strokeDasharray), fill: cs.map((c) => c.fill),
                placed: window.__labeler.points.filter(Boolean).length,
                overlayCircles: document.querySelectorAll('#overlay circle').length,
                badge: !document.getElementById('draft-badge').hidden};
    }""")
    assert style["n"] == 6 and style["placed"] == 0 and style["overlayCircles"] == 0
    assert all(d not in ("none", "") for d in style["dash"]) and set(style["fill"]) == {"none"}
    assert style["badge"]
    page.keyboard.press("Enter")
    ann = wait_saved(page_store, image)
    assert [c for p in ann.keypoints for c in p] == pytest.approx(
        [c for p in preds[image] for c in p], abs=1e-6)
    assert ann.prelabel is not None and ann.prelabel.model == "unet-w12-test"
    assert ann.prelabel.accepted == "as_is" and ann.prelabel.mean_correction_px == 0
    assert wait_crop(page, other_than=image) != image  # one key: saved and the next crop is up
    assert page.errors == []
    # The progress page counts it: one label accepted as is, no point moved.
    page.goto(server.url + "/progress")
    page.wait_for_function("() => document.querySelectorAll('#prelabels tbody tr').length >= 2")
    rows = page.eval_on_selector_all("#prelabels tbody tr", "rs => rs.map(r => r.innerText)")
    assert rows[0].split("\t")[:3] == ["masha", "1", "0"] and rows[-1].startswith("all")
    assert "0.00 px" in rows[0]
    _shoot(page, f"prelabel-progress-{viewport[0]}x{viewport[1]}.png")


def test_drag_corrects_and_backspace_clears(browser: Any, server: LiveServer, page_store: LocalStore,
                                            crops: list[synth.SynthCrop]):
    preds = _predict(page_store, crops)
    page = open_page(browser, server)
    image = wait_crop(page)
    _wait_draft(page)
    crop = crop_of(crops, image)
    # Drag point 1 five crop pixels to the right, then Enter saves it as corrected.
    x, y = preds[image][0]
    sx, sy = screen_point(page, crop, x, y)
    ex, _ = screen_point(page, crop, x + 5, y)
    page.mouse.move(sx, sy)
    page.mouse.down()
    page.mouse.move((sx + ex) / 2, sy, steps=3)
    page.mouse.move(ex, sy, steps=3)
    page.mouse.up()
    page.keyboard.press("Enter")
    ann = wait_saved(page_store, image)
    assert ann.prelabel is not None and ann.prelabel.accepted == "corrected"
    moved = ann.prelabel.corrections_px
    assert moved[0] == pytest.approx(5, abs=0.3) and all(c == 0 for c in moved[1:])
    assert ann.prelabel.mean_correction_px == pytest.approx(5 / 6, abs=0.05)
    # The next crop: Backspace clears the draft and six clicks label it from scratch.
    nxt = wait_crop(page, other_than=image)
    _wait_draft(page)
    page.keyboard.press("Backspace")
    assert page.evaluate("() => document.querySelectorAll('#draft-overlay circle').length") == 0
    c2 = crop_of(crops, nxt)
    for px, py in c2.keypoints:
        click_image(page, c2, px, py)
    ann2 = wait_saved(page_store, nxt)
    assert ann2.prelabel is None
    assert page.errors == []


def test_number_then_click_corrects_one_point(browser: Any, server: LiveServer,
                                              page_store: LocalStore, crops: list[synth.SynthCrop]):
    preds = _predict(page_store, crops)
    page = open_page(browser, server)
    image = wait_crop(page)
    _wait_draft(page)
    crop = crop_of(crops, image)
    tx, ty = crop.keypoints[3]
    page.keyboard.press("4")
    hit = click_image(page, crop, tx, ty)
    page.keyboard.press("Enter")
    ann = wait_saved(page_store, image)
    assert ann.keypoints[3] == pytest.approx(hit, abs=0.05)
    assert ann.prelabel is not None and ann.prelabel.accepted == "corrected"
    want = ((hit[0] - preds[image][3][0]) ** 2 + (hit[1] - preds[image][3][1]) ** 2) ** 0.5
    assert ann.prelabel.corrections_px[3] == pytest.approx(want, abs=0.01)
