"""The label page with fingers, on small screens and at its edges, in a real Chromium with touch
(CDP touch events): the draft's buttons, a finger-sized grab radius, pinch zoom and the touch
loupe, a reject cancelled by touch, messages that never cover the crop, Ctrl/Cmd+Z, the draft's
points in the panel, no 404 for a crop without a prediction, an unreadable crop and an invalid
annotation, Back through the labeler's own last crops (issue 27 items 1-4, 10-15).

One store and one server for the module: queue pages take crops in name order from the front,
the crops a test opens by name (`?image=`) come from the back, so no page holds another's crop.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from browser_fixtures import SECRET, LiveServer, new_page, wait_crop, wait_saved

from app import create_app
from conedata import synth
from conedata.layout import annotation_key, image_key, prediction_key
from conedata.schema import TEMPLATE, Prediction
from conedata.storage import LocalStore

pytestmark = pytest.mark.browser
SHOTS = Path("/tmp/shots/h27a")
VIEWS = {"laptop": (1366, 768), "tablet": (820, 1180), "phone": (390, 844)}
TOUCH = {"has_touch": True, "is_mobile": True}
N = 60
BROKEN = "cone_img/zzz_broken.png"
_names = itertools.count()


@pytest.fixture(scope="module")
def pool(tmp_path_factory: pytest.TempPathFactory) -> tuple[LocalStore, dict[str, synth.SynthCrop]]:
    st = LocalStore(tmp_path_factory.mktemp("touch") / "store")
    crops = list(synth.generate(N, seed=27))
    for c in crops:
        st.put(image_key(c.name), c.data)
    st.put(BROKEN, b"\x89PNG\r\n\x1a\n not really an image")  # named last: no queue page gets it
    return st, {image_key(c.name): c for c in crops}


@pytest.fixture(scope="module")
def srv(pool: tuple[LocalStore, dict[str, synth.SynthCrop]]) -> Iterator[LiveServer]:
    s = LiveServer(create_app({"SECRET_KEY": SECRET, "STORE": pool[0], "NO_AUTH": True}))
    s.start()
    yield s
    s.stop()


_reserved = itertools.count(1)


def reserved(pool: tuple[LocalStore, dict[str, synth.SynthCrop]]) -> synth.SynthCrop:
    """A crop no queue page reaches (the last names), for a test to open by name."""
    return pool[1][sorted(pool[1])[-next(_reserved)]]


def predict(st: LocalStore, c: synth.SynthCrop, dx: float = 0.4) -> list[tuple[float, float]]:
    pts = [(round(x + dx, 3), round(y - dx, 3)) for x, y in c.keypoints]
    st.put(prediction_key(c.name), Prediction(image=c.name, width=c.width, height=c.height,
                                              keypoints=pts, confidence=[0.9] * 6,
                                              model="unet-test").to_json())
    return pts


def open_label(browser: Any, srv: LiveServer, view: str, path: str = "/label",
               wait: bool = True) -> Any:
    w, h = VIEWS[view]
    page = new_page(browser, w, h, **({} if view == "laptop" else TOUCH))
    page.goto(srv.url + path)
    page.fill("#name-input", f"lab{next(_names)}")
    page.click("#name-form button")
    if wait:
        wait_crop(page)
    return page


def st(page: Any, expr: str) -> Any:
    return page.evaluate(f"() => window.__labeler.{expr}")


def touch(page: Any, kind: str, *points: tuple[float, float]) -> None:
    """A CDP touch event: touchStart, touchMove or touchEnd, with the fingers still down."""
    if not hasattr(page, "_cdp"):
        page._cdp = page.context.new_cdp_session(page)
    page._cdp.send("Input.dispatchTouchEvent", {
        "type": kind, "touchPoints": [{"x": x, "y": y, "id": i} for i, (x, y) in enumerate(points)]})


def to_screen(page: Any, x: float, y: float) -> tuple[float, float]:
    return page.evaluate("""([x, y]) => { const r = document.getElementById('crop').getBoundingClientRect(),
        c = window.__labeler.crop; return [r.left + x / c.width * r.width, r.top + y / c.height * r.height]; }""", [x, y])


def rect(page: Any, sel: str) -> dict[str, float]:
    return page.evaluate("(s) => { const r = document.querySelector(s).getBoundingClientRect();"
                         " return {l: r.left, t: r.top, r: r.right, b: r.bottom}; }", sel)


def crop_rect(page: Any) -> dict[str, float]:
    """The crop as it shows (clipped by the stage)."""
    c, w = rect(page, "#crop"), rect(page, "#stage-wrap")
    return {"l": max(c["l"], w["l"]), "t": max(c["t"], w["t"]), "r": min(c["r"], w["r"]), "b": min(c["b"], w["b"])}


def overlaps(a: dict[str, float], b: dict[str, float]) -> bool:
    return a["l"] < b["r"] and b["l"] < a["r"] and a["t"] < b["b"] and b["t"] < a["b"]


def confirm_if_held(page: Any, tap: bool = False) -> None:
    """A warning holds an accepted draft for one more Save (a synthetic cone may look odd)."""
    page.wait_for_function("() => window.__labeler.checking === null")
    if page.locator("#banner").is_visible():
        if tap:
            page.tap("#tb-save")
        else:
            page.keyboard.press("Enter")


def shot(page: Any, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"))


# --- 15 first: no prediction exists yet -------------------------------------------------------------


def test_a_crop_without_a_prediction_logs_no_error(browser: Any, srv: LiveServer) -> None:
    w, h = VIEWS["laptop"]
    page = new_page(browser, w, h)
    logged: list[str] = []
    page.on("console", lambda m: logged.append(m.text) if m.type == "error" else None)
    page.goto(srv.url + "/label")
    page.fill("#name-input", f"lab{next(_names)}")
    with page.expect_response(lambda r: "/api/predictions/" in r.url) as got:
        page.click("#name-form button")
    wait_crop(page)
    assert got.value.status == 204  # "no prediction" is an answer, not an error
    page.wait_for_timeout(200)
    assert not logged and not page.errors, logged
    assert st(page, "points.filter(Boolean).length") == 0
    page.context.close()


# --- 1: the draft's own buttons ------------------------------------------------------------------


def test_touch_accepts_and_clears_a_draft_with_buttons(browser: Any, srv: LiveServer,
                                                       pool: Any) -> None:
    store = pool[0]
    a, b = reserved(pool), reserved(pool)
    predict(store, a)
    predict(store, b)
    page = open_label(browser, srv, "phone", f"/label?image={image_key(a.name)}")
    page.wait_for_function("() => window.__prelabel.prediction && !window.__prelabel.adopted")
    hint = page.inner_html("#draft-badge")
    assert "Accept" in page.inner_text("#draft-accept") and "<kbd>" not in hint, hint
    badge = rect(page, "#draft-badge")
    assert badge["l"] >= 0 and badge["r"] <= VIEWS["phone"][0], badge  # fits the phone
    shot(page, "phone-draft")
    page.tap("#draft-accept")
    confirm_if_held(page, tap=True)
    ann = wait_saved(store, image_key(a.name))
    assert ann.prelabel and ann.prelabel.accepted == "as_is"
    page.goto(f"{srv.url}/label?image={image_key(b.name)}")
    page.wait_for_function("() => window.__prelabel.prediction && !window.__prelabel.adopted")
    page.tap("#draft-clear")
    page.wait_for_function("() => !window.__prelabel.prediction")
    assert page.locator("#draft-badge").is_hidden() and "Draft cleared" in page.inner_text("#toast")
    assert st(page, "points.filter(Boolean).length") == 0
    assert not page.errors
    page.context.close()


# --- 2, 3: a finger's grab radius, pinch zoom, the touch loupe ------------------------------------


def test_a_finger_grabs_the_nearest_point_within_22_px(browser: Any, srv: LiveServer) -> None:
    page = open_label(browser, srv, "phone")
    c = st(page, "crop")
    x0, y0 = c["width"] * 0.3, c["height"] * 0.5
    sx, sy = to_screen(page, x0, y0)
    touch(page, "touchStart", (sx, sy))
    touch(page, "touchEnd")
    page.wait_for_function("() => window.__labeler.points[0]")
    p1 = st(page, "points[0]")
    # 15 px from point 1: the finger takes it (at 8 px the old radius placed point 2 instead).
    touch(page, "touchStart", (sx + 15, sy))
    touch(page, "touchMove", (sx + 15, sy + 20))
    touch(page, "touchMove", (sx + 15, sy + 40))
    touch(page, "touchEnd")
    moved = st(page, "points[0]")
    assert st(page, "points[1]") is None, "a drag 15 px away placed a point instead of moving one"
    assert moved["y"] > p1["y"] + 1, (p1, moved)
    # Two points 20 px apart; a finger 6 px from point 2 and 14 px from point 1 takes point 2.
    ax, ay = to_screen(page, moved["x"], moved["y"])
    touch(page, "touchStart", (ax + 20, ay))
    touch(page, "touchEnd")
    page.wait_for_function("() => window.__labeler.points[1]")
    p2 = st(page, "points[1]")
    touch(page, "touchStart", (ax + 14, ay))
    touch(page, "touchMove", (ax + 14, ay - 20))
    touch(page, "touchMove", (ax + 14, ay - 40))
    touch(page, "touchEnd")
    assert st(page, "points[0]") == moved and st(page, "points[1]")["y"] < p2["y"] - 1
    assert not page.errors
    page.context.close()


def test_pinch_zooms_about_the_fingers_and_the_loupe_follows_a_finger(browser: Any,
                                                                     srv: LiveServer) -> None:
    page = open_label(browser, srv, "tablet")
    c = st(page, "crop")
    # One finger: the loupe shows the spot beside the crop, the point goes where the finger lifts.
    sx, sy = to_screen(page, c["width"] * 0.4, c["height"] * 0.6)
    touch(page, "touchStart", (sx, sy))
    touch(page, "touchMove", (sx + 6, sy + 4))
    assert page.locator("#loupe").is_visible()
    loupe = rect(page, "#loupe")
    assert not overlaps(loupe, crop_rect(page)), (loupe, crop_rect(page))
    assert st(page, "points[0]") is None  # not yet: the finger is still down
    touch(page, "touchEnd")
    assert page.locator("#loupe").is_hidden()
    lifted = page.evaluate("""([x, y]) => { const r = document.getElementById('crop').getBoundingClientRect(),
        c = window.__labeler.crop; return [(x - r.left) / r.width * c.width, (y - r.top) / r.height * c.height]; }""",
                           [sx + 6, sy + 4])
    p = st(page, "points[0]")
    assert abs(p["x"] - lifted[0]) < 0.05 and abs(p["y"] - lifted[1]) < 0.05
    # Two fingers spread from 80 to 200 px apart about (mx, my): 2.5 times the zoom, and the image
    # point under their midpoint stays under it.
    wrap = rect(page, "#stage-wrap")
    mx, my = (wrap["l"] + wrap["r"]) / 2 + 30, (wrap["t"] + wrap["b"]) / 2 - 20
    before = page.evaluate("""([x, y]) => { const r = document.getElementById('crop').getBoundingClientRect(),
        c = window.__labeler.crop; return [(x - r.left) / r.width * c.width, (y - r.top) / r.height * c.height]; }""", [mx, my])
    z0 = st(page, "scale")
    touch(page, "touchStart", (mx - 40, my), (mx + 40, my))
    for half in (60, 80, 100):
        touch(page, "touchMove", (mx - half, my), (mx + half, my))
    touch(page, "touchEnd")
    z1 = st(page, "scale")
    after = page.evaluate("""([x, y]) => { const r = document.getElementById('crop').getBoundingClientRect(),
        c = window.__labeler.crop; return [(x - r.left) / r.width * c.width, (y - r.top) / r.height * c.height]; }""", [mx, my])
    assert abs(z1 / z0 - 2.5) < 0.05, (z0, z1)
    assert abs(after[0] - before[0]) < 0.5 and abs(after[1] - before[1]) < 0.5, (before, after)
    assert st(page, "points.filter(Boolean).length") == 1  # the pinch placed nothing
    shot(page, "tablet-pinched")
    assert not page.errors
    page.context.close()


# --- 4, 13 and the screenshots: a draft, a reject, a warning at three sizes ---------------------


@pytest.mark.parametrize("view", list(VIEWS))
def test_messages_and_the_loupe_never_cover_the_crop(browser: Any, srv: LiveServer, pool: Any,
                                                     view: str) -> None:
    store = pool[0]
    c = reserved(pool)
    pts = predict(store, c)
    page = open_label(browser, srv, view, f"/label?image={image_key(c.name)}")
    page.wait_for_function("() => window.__prelabel.prediction && !window.__prelabel.adopted")
    page.wait_for_timeout(100)  # the stage refits to the room the badge leaves
    assert not overlaps(rect(page, "#draft-badge"), crop_rect(page))
    shot(page, f"{view}-draft")
    # 12: the draft's points fill the panel's rows, and the panel says how to accept them.
    page.wait_for_selector("#draft-note:not([hidden])")
    rows = page.locator("#points li .st").all_inner_texts()
    assert rows == [f"{x:.2f}, {y:.2f} draft" for x, y in pts], rows
    assert page.locator("#points li.next").count() == 0  # no "next point" while a draft is up
    assert ("Enter or Accept" if view == "laptop" else "Accept saves") in page.inner_text("#draft-note")
    if view == "laptop":
        page.keyboard.press("Backspace")
        x, y = to_screen(page, c.width * 0.5, c.height * 0.5)
        page.mouse.move(x, y)
        page.mouse.move(x + 3, y + 3)
        assert page.locator("#loupe").is_visible()
        assert not overlaps(rect(page, "#loupe"), crop_rect(page))
        page.click("#tb-reject")
    else:
        page.tap("#draft-clear")
        page.tap("#tb-reject")
    page.wait_for_selector("#reject-cancel")
    page.wait_for_timeout(100)
    assert not overlaps(rect(page, "#banner"), crop_rect(page))
    shot(page, f"{view}-reject")
    if view == "laptop":
        page.click("#reject-cancel")
    else:
        page.tap("#reject-cancel")  # a touch screen has no Esc
    assert page.locator("#banner").is_hidden() and st(page, "rejectMode") is False
    # Left and right swapped: the warning holds the save, below the crop.
    flipped = [dict(zip("xy", c.keypoints[j], strict=True)) for j in TEMPLATE.flip_idx]
    page.evaluate("(p) => { window.conedataLabeler.setPoints(p, {check: false});"
                  " window.conedataLabeler.finish(); }", flipped)
    page.wait_for_selector("#banner:not([hidden])")
    page.wait_for_timeout(100)
    assert "swapped" in page.inner_text("#banner")
    assert not overlaps(rect(page, "#banner"), crop_rect(page))
    shot(page, f"{view}-warning")
    assert store.etag(annotation_key(c.name)) is None  # nothing was saved or rejected
    assert not page.errors
    page.context.close()


# --- 10, 11: Back walks the labeler's own last crops; Ctrl/Cmd+Z --------------------------------


def test_back_walks_the_last_crops_saved_and_ctrl_z_undoes(browser: Any, srv: LiveServer,
                                                          pool: Any) -> None:
    store, crops = pool
    page = open_label(browser, srv, "laptop")
    c = st(page, "crop")
    for f in (0.3, 0.6):
        page.mouse.click(*to_screen(page, c["width"] * f, c["height"] * f))
    n = "points.filter(Boolean).length"
    for mod in ("Control", "Meta"):  # 11: as in every editor
        page.keyboard.press(f"{mod}+z")
        assert st(page, n) == 1, mod
        page.keyboard.press(f"{mod}+Shift+z")
        assert st(page, n) == 2, mod
    saved = []
    for _ in range(3):
        image = wait_crop(page, other_than=saved[-1] if saved else None)
        pts = [dict(zip("xy", p, strict=True)) for p in crops[image].keypoints]
        page.evaluate("(p) => window.conedataLabeler.setPoints(p, {check: false})", pts)
        page.keyboard.press("Enter")
        saved.append(image)
    for image in saved:
        wait_saved(store, image)
    for image in reversed(saved):  # B, B, B: the last saved, then the ones before
        page.keyboard.press("b")
        page.wait_for_function("(i) => window.__labeler.crop.image === i && window.__labeler.crop.width"
                               " && window.__labeler.points.every(Boolean)", arg=image)
    page.keyboard.press("b")  # nothing older: it says so and stays
    assert "oldest" in page.inner_text("#toast") and st(page, "crop.image") == saved[0]
    page.keyboard.press("s")  # skip on a saved crop keeps its label, and goes forward
    assert "as it was saved" in page.inner_text("#toast")
    assert "released" not in page.inner_text("#toast")
    page.wait_for_function("(i) => window.__labeler.crop.image === i", arg=saved[1])
    assert store.etag(annotation_key(saved[0])) is not None
    assert not page.errors
    page.context.close()


# --- 14: an unreadable crop, an annotation the schema refuses -----------------------------------


def test_an_unreadable_crop_and_an_invalid_annotation_say_so(browser: Any, srv: LiveServer,
                                                             pool: Any) -> None:
    store, crops = pool
    bad = reserved(pool)
    store.put(annotation_key(bad.name), json.dumps({
        "schema_version": 1, "image": image_key(bad.name), "width": bad.width,
        "height": bad.height, "status": "labeled", "keypoints": [[1, 2]], "visibility": [2],
        "color": "blue_cone", "labeler": "someone"}).encode())
    page = open_label(browser, srv, "phone", f"/label?image={BROKEN}", wait=False)
    page.wait_for_selector("#unreadable-skip")
    assert "cannot be read" in page.inner_text("#stage-msg")
    assert "Infinity" not in page.inner_text(".side") and "0 × 0" not in page.inner_text(".side")
    # The queue hands such a crop out too, saying why (it answered 422 and stuck at it).
    others = [k for k in crops if k != BROKEN]
    status, body = page.evaluate("""async (ex) => {
        const s = await (await fetch('/api/session')).json();
        const r = await fetch('/api/next', {method: 'POST', headers: {'Content-Type': 'application/json',
          'X-CSRF-Token': s.csrf_token}, body: JSON.stringify({exclude: ex})});
        return [r.status, r.status === 200 ? await r.json() : await r.text()]; }""", others)
    assert status == 200 and body["image"] == BROKEN and "not an image" in body["unreadable"], (status, body)
    page.tap("#unreadable-skip")
    wait_crop(page)
    page.goto(f"{srv.url}/label?image={image_key(bad.name)}")
    wait_crop(page)
    page.wait_for_selector("#review-note:not([hidden])")
    note = page.inner_text("#review-note")
    assert "invalid" in note and "keypoints" in note, note
    assert not overlaps(rect(page, "#review-note"), crop_rect(page))
    assert not page.errors
    page.context.close()
