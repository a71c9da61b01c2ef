"""The label page in a real Chromium: a model draft is checked and held like six clicks, a click
ends reject mode, and Back on a gold crop shows the labeler's own answer, editable (issue 24
items 5, 6, 7)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from browser_fixtures import (
    LiveServer,
    click_image,
    crop_of,
    log_in,
    new_page,
    open_page,
    screen_point,
    wait_crop,
    wait_saved,
)
from pipeline_data import put_crop

from app.auth import add_user
from conedata import synth
from conedata.layout import annotation_key, gold_answer_key, gold_key, image_key, prediction_key
from conedata.schema import TEMPLATE, Prediction, parse_annotation
from conedata.storage import LocalStore

pytestmark = pytest.mark.browser
SHOTS = Path("/tmp/shots/holds")
VIEWPORTS = [(1366, 768), (820, 1180), (390, 844)]


def shot(page: Any, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"))


def state(page: Any, expr: str) -> Any:
    return page.evaluate(f"() => window.__labeler.{expr}")


def _mirrored_draft(store: LocalStore, crop: synth.SynthCrop) -> None:
    """A model's draft of `crop` with left and right swapped (the points in mirrored order)."""
    pts = [crop.keypoints[j] for j in TEMPLATE.flip_idx]
    store.put(prediction_key(crop.name), Prediction(
        image=crop.name, width=crop.width, height=crop.height, keypoints=pts,
        confidence=[0.9] * 6, model="unet-test").to_json())


@pytest.mark.parametrize("viewport", VIEWPORTS, ids=["laptop", "tablet", "phone"])
def test_a_draft_is_checked_and_held_like_six_clicks(browser: Any, server: LiveServer,
                                                     page_store: LocalStore,
                                                     crops: list[synth.SynthCrop],
                                                     viewport: tuple[int, int]) -> None:
    for c in crops:
        _mirrored_draft(page_store, c)
    touch = viewport[0] < 1000
    if touch:  # a tablet or phone: the toolbar's Save is its Enter
        page = new_page(browser, *viewport, has_touch=True, is_mobile=True)
        page.goto(server.url + "/label")
        page.fill("#name-input", "tess")
        page.tap("#name-form button")
    else:
        page = open_page(browser, server, width=viewport[0], height=viewport[1])
    image = wait_crop(page)
    page.wait_for_function("() => window.__prelabel.prediction && !window.__prelabel.adopted")

    def enter() -> None:
        if touch:
            page.tap("#tb-save")
        else:
            page.keyboard.press("Enter")

    enter()
    # Held on this crop with the swap warning, as the sixth click would be; nothing saved.
    page.wait_for_selector("#banner:not([hidden])", timeout=5000)
    assert "Left and right look swapped" in page.inner_text("#banner")
    if touch:  # no keys to name on a touch screen: the toolbar's buttons
        assert "Save save as is" in page.inner_text("#banner") and "flip" not in page.inner_text("#banner")
    shot(page, f"draft-held-{viewport[0]}x{viewport[1]}")
    time.sleep(0.4)
    assert page_store.etag(annotation_key(image.split("/", 1)[1])) is None
    assert state(page, "crop.image") == image
    enter()  # saved as it is, on the labeler's word
    ann = wait_saved(page_store, image.split("/", 1)[1])
    assert ann.prelabel is not None and ann.prelabel.accepted == "as_is"
    nxt = wait_crop(page, other_than=image)
    time.sleep(0.4)  # a late answer about the saved crop must not land on this one
    assert page.locator("#banner").is_hidden() and state(page, "warnings.length") == 0
    assert page.inner_text("#warnings") == ""
    page.wait_for_function("() => window.__prelabel.prediction && !window.__prelabel.adopted")
    enter()
    page.wait_for_selector("#banner:not([hidden])", timeout=5000)
    if not touch:
        page.keyboard.press("f")  # flip left and right, and save: the draft, corrected
        fixed = wait_saved(page_store, nxt.split("/", 1)[1])
        crop = crop_of(crops, nxt)
        assert fixed.keypoints[0] == pytest.approx(crop.keypoints[0], abs=1e-3)
        assert fixed.prelabel is not None and fixed.prelabel.accepted == "corrected"
    assert not page.errors
    page.context.close()


def test_a_click_on_the_crop_leaves_reject_mode(browser: Any, server: LiveServer,
                                                page_store: LocalStore,
                                                crops: list[synth.SynthCrop]) -> None:
    page = open_page(browser, server, width=1366, height=768)
    image = wait_crop(page)
    crop = crop_of(crops, image)
    page.keyboard.press("r")
    page.wait_for_selector("#banner:not([hidden])", timeout=5000)
    assert state(page, "rejectMode") is True
    click_image(page, crop, *crop.keypoints[0])
    assert page.locator("#banner").is_hidden() and state(page, "rejectMode") is False
    page.keyboard.press("1")  # selects point 1, as a digit does outside reject mode
    assert state(page, "selected") == 0
    click_image(page, crop, *crop.keypoints[1])  # re-places point 1
    time.sleep(0.3)
    assert page_store.etag(annotation_key(crop.name)) is None  # nothing rejected
    assert state(page, "points.filter(Boolean).length") == 1
    # Any other way the banner goes (here: a warning replacing it) ends the mode too.
    page.keyboard.press("r")
    page.evaluate("() => window.conedataLabeler.showBanner('a warning', '')")
    page.keyboard.press("2")
    assert state(page, "selected") == 1 and page_store.etag(annotation_key(crop.name)) is None
    assert not page.errors


@pytest.fixture
def gold_server(tmp_path: Path, crops: list[synth.SynthCrop],
                live_server: Callable[[dict[str, Any]], LiveServer]) -> tuple[LiveServer, LocalStore]:
    """A gold crop labelled by gilda (her label is the gold one) and crops to label; lena labels,
    every crop she gets may be gold."""
    st = LocalStore(tmp_path / "gold-store")
    g = crops[0]
    put_crop(st, g, labeler="gilda")
    st.put(gold_key(g.name), st.get(annotation_key(g.name))[0])
    for c in crops[1:]:
        st.put(image_key(c.name), c.data)
    users = tmp_path / "users.json"
    add_user(users, "lena", "lena-password", "labeler")
    return live_server({"STORE": st, "USERS_FILE": str(users), "GOLD_RATE": 1.0}), st


def test_back_on_a_gold_crop_shows_her_answer_editable(browser: Any, gold_server: Any,
                                                       crops: list[synth.SynthCrop]) -> None:
    server, st = gold_server
    g = crops[0]
    page = log_in(browser, server, "lena", "/label")
    image = wait_crop(page)
    assert image == image_key(g.name)  # the gold crop, unannounced
    for x, y in g.keypoints:
        click_image(page, g, x, y + 1.0)  # her answer: a pixel low
    answer_key = gold_answer_key(g.name, "lena")
    deadline = time.monotonic() + 10
    while st.etag(answer_key) is None and time.monotonic() < deadline:
        time.sleep(0.05)
    wait_crop(page, other_than=image)
    page.keyboard.press("b")
    page.wait_for_function("(img) => window.__labeler.crop.image === img"
                           " && window.__labeler.points.every(Boolean)", arg=image)
    # Her points, editable, and no word of gold or of who made the gold label.
    assert state(page, "points[0].y") == pytest.approx(g.keypoints[0][1] + 1.0, abs=0.2)
    assert state(page, "crop.readOnly") is False
    assert page.locator("#review-note").is_hidden()
    assert "gilda" not in page.inner_text("body") and "gold" not in page.inner_text("body").lower()
    shot(page, "gold-back-1366x768")
    page.keyboard.press("1")
    sx, sy = screen_point(page, g, *g.keypoints[0])
    page.mouse.click(sx, sy)  # point 1 where it belongs
    page.keyboard.press("Enter")
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        fixed = parse_annotation(st.get(answer_key)[0])
        if fixed.revision == 2:
            break
        time.sleep(0.05)
    assert fixed.revision == 2 and fixed.labeler == "lena"
    assert fixed.keypoints[0][1] == pytest.approx(g.keypoints[0][1], abs=0.2)
    assert parse_annotation(st.get(annotation_key(g.name))[0]).labeler == "gilda"
    assert not page.errors
