"""What a labeler touches on the labeling page, in a real Chromium: numbering, drafts, zoom and pan,
the loupe, clicks near points, warnings, phones, messages (issue 15 items 7-14)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
from browser_fixtures import (
    LiveServer,
    click_image,
    crop_of,
    new_page,
    open_page,
    screen_point,
    wait_crop,
    wait_saved,
)

from app import create_app
from conedata import synth
from conedata.layout import annotation_key, image_key
from conedata.schema import parse_annotation
from conedata.storage import LocalStore

pytestmark = pytest.mark.browser
SHOTS = Path("/tmp/shots/labelui")


def shot(page: Any, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"))


def state(page: Any, expr: str) -> Any:
    return page.evaluate(f"() => window.__labeler.{expr}")


def label(page: Any, crop: synth.SynthCrop, points: Any = None) -> None:
    """Six clicks; confirm a warning if the page holds the save for one."""
    for x, y in points or crop.keypoints:
        click_image(page, crop, x, y)


def toast_text(page: Any) -> str:
    page.wait_for_selector("#toast:not([hidden])")
    return page.inner_text("#toast")


# --- 7: one numbering ----------------------------------------------------------------------------


def test_warnings_number_points_like_the_keys(browser: Any, server: LiveServer,
                                              crops: list[synth.SynthCrop]) -> None:
    page = open_page(browser, server)
    crop = crop_of(crops, wait_crop(page))
    pts = list(crop.keypoints)
    pts[1], pts[2] = pts[2], pts[1]  # stripe bottom and top of the left side swapped in height
    label(page, crop, pts)
    page.wait_for_selector("#banner:not([hidden])")
    banner = page.inner_text("#banner")
    assert "point 2 stripe bottom left is not above point 1 base left" not in banner
    assert "point 3 stripe top left is not above point 2 stripe bottom left" in banner, banner
    assert "point 3 stripe top left" in page.inner_text("#warnings")
    warned = page.evaluate("() => window.__labeler.warnings.flatMap((w) => w.points)")
    page.keyboard.press("3")  # the key the warning names selects a point it highlights
    assert state(page, "selected") == 2 and 2 in warned
    assert not page.errors


# --- 8: B keeps the draft --------------------------------------------------------------------------


def test_back_and_return_keeps_the_points_of_the_crop_left(browser: Any, server: LiveServer,
                                                          page_store: LocalStore,
                                                          crops: list[synth.SynthCrop]) -> None:
    page = open_page(browser, server)
    first = wait_crop(page)
    label(page, crop_of(crops, first))
    wait_saved(page_store, first)
    second = wait_crop(page, other_than=first)
    crop = crop_of(crops, second)
    for x, y in crop.keypoints[:2]:
        click_image(page, crop, x, y)
    draft = state(page, "points")
    page.keyboard.press("b")
    page.wait_for_function("(img) => window.__labeler.crop.image === img", arg=first)
    page.wait_for_function("() => window.__labeler.points.every(Boolean)")
    page.keyboard.press("Enter")  # save the fix; the page returns to the crop it left
    wait_saved(page_store, first, revision=2)
    assert wait_crop(page, other_than=first) == second
    assert state(page, "points") == draft
    page.keyboard.press("z")  # its undo history came back too
    assert state(page, "points.filter(Boolean).length") == 1
    assert not page.errors


# --- 9: fit, wheel zoom at the pointer, pan, refit ----------------------------------------------


def test_each_crop_opens_fitted_and_wheel_zoom_keeps_the_point_under_the_pointer(
        browser: Any, server: LiveServer, crops: list[synth.SynthCrop]) -> None:
    page = open_page(browser, server)
    first = wait_crop(page)
    crop = crop_of(crops, first)
    fit = state(page, "scale")
    sx, sy = screen_point(page, crop, crop.width * 0.3, crop.height * 0.7)
    page.mouse.move(sx, sy)
    before = page.evaluate(
        f"() => {{ const r = document.getElementById('crop').getBoundingClientRect();"
        f" return [({sx} - r.left) / r.width, ({sy} - r.top) / r.height]; }}")
    for _ in range(4):
        page.mouse.wheel(0, -100)
        time.sleep(0.05)
    page.wait_for_function(f"() => window.__labeler.scale > {fit} * 2")
    after = page.evaluate(
        f"() => {{ const r = document.getElementById('crop').getBoundingClientRect();"
        f" return [({sx} - r.left) / r.width, ({sy} - r.top) / r.height]; }}")
    scale = state(page, "scale")
    # The same image point under the pointer, to within the rounding of the stage and the pointer.
    assert abs(after[0] - before[0]) * crop.width * scale <= 1.5
    assert abs(after[1] - before[1]) * crop.height * scale <= 1.5
    # Space+drag pans and places nothing; the middle button pans too.
    box = page.locator("#crop").bounding_box()
    page.keyboard.down(" ")
    page.mouse.down()
    page.mouse.move(sx + 60, sy + 25, steps=4)
    page.mouse.up()
    page.keyboard.up(" ")
    moved = page.locator("#crop").bounding_box()
    assert abs(moved["x"] - box["x"] - 60) <= 1 and abs(moved["y"] - box["y"] - 25) <= 1
    page.mouse.down(button="middle")
    page.mouse.move(sx + 20, sy + 25, steps=4)
    page.mouse.up(button="middle")
    assert abs(page.locator("#crop").bounding_box()["x"] - moved["x"] + 40) <= 1
    assert state(page, "points.filter(Boolean).length") == 0
    shot(page, "label_1366_zoomed_panned")
    page.keyboard.press("0")  # refit
    assert state(page, "zoom") is None and state(page, "scale") == fit
    page.mouse.wheel(0, -300)
    page.wait_for_function(f"() => window.__labeler.scale > {fit}")
    page.keyboard.press("s")  # the next crop opens fitted and centred, not at this zoom
    image = wait_crop(page, other_than=first)
    nxt = crop_of(crops, image)
    assert state(page, "zoom") is None
    wrap = page.locator("#stage-wrap").bounding_box()
    img = page.locator("#crop").bounding_box()
    assert img["width"] <= wrap["width"] and img["height"] <= wrap["height"]
    assert abs((img["x"] - wrap["x"]) - (wrap["x"] + wrap["width"] - img["x"] - img["width"])) <= 2
    assert img["width"] == pytest.approx(nxt.width * state(page, "scale"), abs=1)
    assert not page.errors


# --- 10: the loupe follows the new crop ------------------------------------------------------------


LOUPE_VS_CROP = """([mx, my]) => {
  const S = window.__labeler, img = document.getElementById('crop');
  const r = img.getBoundingClientRect();
  const x = Math.floor((mx - r.left) / r.width * S.crop.width);
  const y = Math.floor((my - r.top) / r.height * S.crop.height);
  const c = document.createElement('canvas');
  c.width = S.crop.width; c.height = S.crop.height;
  const cx = c.getContext('2d');
  cx.drawImage(img, 0, 0);
  const want = Array.from(cx.getImageData(x, y, 1, 1).data.slice(0, 3));
  const loupe = document.getElementById('loupe');
  const got = Array.from(loupe.getContext('2d').getImageData(loupe.width / 2 + 2, loupe.height / 2 + 2, 1, 1).data.slice(0, 3));
  return {want, got, hidden: loupe.hidden};
}"""


def test_the_loupe_shows_the_new_crop_after_a_save(browser: Any, server: LiveServer,
                                                   page_store: LocalStore,
                                                   crops: list[synth.SynthCrop]) -> None:
    page = open_page(browser, server)
    first = wait_crop(page)
    crop = crop_of(crops, first)
    mouse = screen_point(page, crop, *crop.keypoints[-1])
    label(page, crop)  # the mouse stays where the sixth click left it
    wait_saved(page_store, first)
    second = wait_crop(page, other_than=first)
    page.wait_for_function("() => !document.getElementById('loupe').hidden")
    got = page.evaluate(LOUPE_VS_CROP, list(mouse))
    assert not got["hidden"]
    assert max(abs(a - b) for a, b in zip(got["got"], got["want"], strict=True)) <= 8, (second, got)
    assert not page.errors


# --- 11: a click near a placed point places the next one ------------------------------------------


def test_a_click_near_a_placed_point_places_the_next(browser: Any, server: LiveServer,
                                                     crops: list[synth.SynthCrop]) -> None:
    page = open_page(browser, server)
    crop = crop_of(crops, wait_crop(page))
    x, y = crop.keypoints[0]
    click_image(page, crop, x, y)
    sx, sy = screen_point(page, crop, x, y)
    page.mouse.click(sx + 4, sy - 3)  # within the 8 px that grab point 1
    assert state(page, "points.filter(Boolean).length") == 2
    p1, p2 = state(page, "points[0]"), state(page, "points[1]")
    assert p1["x"] == pytest.approx(x, abs=0.5 / state(page, "scale") + 0.01)
    scale = state(page, "scale")
    assert (p2["x"] - p1["x"]) * scale == pytest.approx(4, abs=1)
    assert (p2["y"] - p1["y"]) * scale == pytest.approx(-3, abs=1)
    # With all six set, a click says why it placed nothing.
    page.evaluate("() => window.conedataLabeler.setPoints("
                  "window.__labeler.points.map((p, i) => p || {x: 1 + i, y: 1 + i, v: 2}))")
    page.mouse.click(sx + 4, sy - 3)
    assert "All six points are set" in toast_text(page)
    assert not page.errors


# --- 12: non-blocking warnings are seen ---------------------------------------------------------


def test_a_warning_holds_the_save_for_one_enter(browser: Any, server: LiveServer,
                                                page_store: LocalStore,
                                                crops: list[synth.SynthCrop]) -> None:
    page = open_page(browser, server)
    image = wait_crop(page)
    crop = crop_of(crops, image)
    # A small cone's points under the large cone's template: stripe_height, a mild warning.
    page.evaluate("() => window.__labeler.color = 'large_orange_cone'")
    label(page, crop)
    page.wait_for_selector("#banner:not([hidden])")
    assert "Check before saving" in page.inner_text("#banner")
    assert "far from the cone template" in page.inner_text("#banner")
    shot(page, "label_1366_warning_held")
    time.sleep(0.4)
    assert page_store.etag(annotation_key(image)) is None  # held, not saved behind the labeler's back
    page.keyboard.press("Enter")
    assert wait_saved(page_store, image).color == "large_orange_cone"
    assert not page.errors


# --- 13: phones and tablets ----------------------------------------------------------------------


@pytest.mark.parametrize("size", [(390, 844), (820, 1180)], ids=["phone", "tablet"])
def test_phone_and_tablet_layout_with_a_toolbar(browser: Any, server: LiveServer,
                                                page_store: LocalStore, crops: list[synth.SynthCrop],
                                                size: tuple[int, int]) -> None:
    page = new_page(browser, *size, has_touch=True, is_mobile=True, device_scale_factor=2)
    page.goto(server.url + "/label")
    page.fill("#name-input", "tess")
    page.tap("#name-form button")
    image = wait_crop(page)
    crop = crop_of(crops, image)
    shot(page, f"label_{size[0]}")
    # Nothing overflows sideways; the crop fills most of the width; the side panel is below it.
    assert page.evaluate("() => document.documentElement.scrollWidth") <= size[0]
    img = page.locator("#crop").bounding_box()
    assert img["width"] >= 0.8 * size[0] or img["height"] >= 0.5 * size[1], img
    side = page.locator(".side").bounding_box()
    assert side["y"] >= img["y"] + img["height"] - 1 and side["width"] >= size[0] - 2
    # Taps place points; the toolbar undoes, sets the colour, skips and rejects.
    x, y = screen_point(page, crop, *crop.keypoints[0])
    page.touchscreen.tap(x, y)
    assert state(page, "points.filter(Boolean).length") == 1
    page.tap("#tb-undo")
    assert state(page, "points.filter(Boolean).length") == 0
    page.select_option("#tb-color", "blue_cone")
    assert state(page, "color") == "blue_cone"
    page.tap("#tb-x")
    assert state(page, "points[0].v") == 0
    # Zoom and pan by the toolbar: no wheel, no keys on a phone.
    fit = state(page, "scale")
    page.tap("#tb-zoom-in")
    page.tap("#tb-zoom-in")
    assert state(page, "scale") > fit
    page.tap("#tb-pan")
    before = page.locator("#crop").bounding_box()
    cx, cy = size[0] / 2, img["y"] + img["height"] / 2
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx - 30, cy - 20, steps=3)
    page.mouse.up()
    after = page.locator("#crop").bounding_box()
    assert abs(after["x"] - before["x"] + 30) <= 1 and abs(after["y"] - before["y"] + 20) <= 1
    assert state(page, "points.filter(Boolean).length") == 1  # the drag placed nothing
    page.tap("#tb-pan")
    page.tap("#tb-fit")
    assert state(page, "zoom") is None
    page.tap("#tb-skip")
    assert "Skipped" in toast_text(page)
    second = wait_crop(page, other_than=image)
    page.tap("#tb-reject")
    page.wait_for_selector("#banner button.reason")
    shot(page, f"label_{size[0]}_reject")
    page.tap("#banner button.reason:nth-child(5)")  # blurry
    ann = wait_saved(page_store, second)
    assert ann.status == "rejected" and ann.reject_reason == "blurry"
    for path in ("/review", "/progress"):
        page.goto(server.url + path)
        page.wait_for_load_state("networkidle")
        assert page.evaluate("() => document.documentElement.scrollWidth") <= size[0], path
        shot(page, f"{path[1:]}_{size[0]}")
    assert not page.errors
    page.context.close()


def test_laptop_screenshot(browser: Any, server: LiveServer,
                           crops: list[synth.SynthCrop]) -> None:
    page = open_page(browser, server, width=1366, height=768)
    crop = crop_of(crops, wait_crop(page))
    for x, y in crop.keypoints[:3]:
        click_image(page, crop, x, y)
    page.mouse.move(*screen_point(page, crop, *crop.keypoints[3]))
    shot(page, "label_1366")
    page.keyboard.press("?")
    shot(page, "label_1366_help")
    assert page.evaluate("() => document.documentElement.scrollWidth") <= 1366


# --- 14: the small ones --------------------------------------------------------------------------


def test_enter_short_of_six_skip_and_help_say_what_happens(browser: Any, server: LiveServer,
                                                          page_store: LocalStore,
                                                          crops: list[synth.SynthCrop]) -> None:
    page = open_page(browser, server)
    image = wait_crop(page)
    crop = crop_of(crops, image)
    for x, y in crop.keypoints[:2]:
        click_image(page, crop, x, y)
    page.keyboard.press("Enter")
    msg = toast_text(page)
    assert "2 of 6 points placed" in msg and "3 stripe top left" in msg, msg
    assert page_store.etag(annotation_key(image)) is None
    page.keyboard.press("s")
    assert "Skipped" in toast_text(page) and image.split("/")[-1] in page.inner_text("#toast")
    wait_crop(page, other_than=image)
    page.keyboard.press("?")
    assert page.locator("#help").is_visible()
    page.mouse.click(5, 400)  # outside the box
    assert page.locator("#help").is_hidden()
    assert not page.errors


def test_the_large_orange_cone_rule_is_shown(browser: Any, server: LiveServer) -> None:
    page = open_page(browser, server)
    assert "lower" in page.inner_text("#rule")
    page.evaluate("() => { window.__labeler.color = 'blue_cone'; window.conedataLabeler.draw(); }")
    assert "active" not in (page.get_attribute("#rule", "class") or "")
    page.select_option("#tb-color", "large_orange_cone")
    assert "active" in page.get_attribute("#rule", "class")
    shot(page, "label_1366_large_orange_rule")
    page.keyboard.press("?")
    assert "label the lower stripe" in page.inner_text("#help")


def test_an_edit_from_review_returns_to_review(browser: Any, server: LiveServer,
                                               page_store: LocalStore,
                                               crops: list[synth.SynthCrop]) -> None:
    c = crops[0]
    ann = {"schema_version": 1, "image": image_key(c.name), "width": c.width, "height": c.height,
           "status": "labeled", "keypoints": c.keypoints, "visibility": c.visibility,
           "color": c.color, "labeler": "masha", "revision": 1}
    page_store.put(annotation_key(c.name), parse_annotation(ann).to_json())
    page = open_page(browser, server)
    page.goto(server.url + "/review?status=labeled")
    page.wait_for_selector(".grid .card")
    page.click(".grid .card")
    page.wait_for_url("**/label?image=*")
    page.wait_for_function("() => window.__labeler.points.every(Boolean)")
    page.keyboard.press("1")
    page.keyboard.press("ArrowUp")
    page.keyboard.press("Enter")
    page.wait_for_url("**/review?status=labeled", timeout=10000)
    assert wait_saved(page_store, image_key(c.name), revision=2).labeler == "masha"
    assert not page.errors


def test_a_wrong_password_keeps_the_name(tmp_path: Path) -> None:
    from app.auth import add_user

    users = tmp_path / "users.json"
    add_user(users, "lara", "a-long-password", "labeler")
    app = create_app({"TESTING": True, "STORE": LocalStore(tmp_path / "s"),
                      "USERS_FILE": str(users), "SECRET_KEY": "x" * 40})
    c = app.test_client()
    page = c.get("/login").get_data(as_text=True)
    token = page.split('name="csrf_token" value="')[1].split('"')[0]
    r = c.post("/login", data={"csrf_token": token, "username": "lara", "password": "wrong"})
    html = r.get_data(as_text=True)
    assert r.status_code == 401 and 'value="lara"' in html
    assert 'type="password" autocomplete="current-password" required autofocus' in html


def test_large_orange_cones_are_prefilled_as_large(tmp_path: Path) -> None:
    st = LocalStore(tmp_path / "s")
    large = [c for c in synth.generate(80, seed=4) if c.color == "large_orange_cone"][:8]
    for c in large:
        st.put(image_key(c.name), c.data)
    app = create_app({"TESTING": True, "STORE": st, "NO_AUTH": True, "SECRET_KEY": "x" * 40})
    c = app.test_client()
    token = c.get("/api/session").json["csrf_token"]
    token = c.post("/api/session", json={"labeler": "ann"},
                   headers={"X-CSRF-Token": token}).json["csrf_token"]
    colors = []
    for _ in large:
        r = c.post("/api/next", json={}, headers={"X-CSRF-Token": token})
        colors.append(r.json["color"])
        c.delete(f"/api/claims/{r.json['image']}?skip=1", headers={"X-CSRF-Token": token})
    assert "orange_cone" not in colors, colors
    assert colors.count("large_orange_cone") >= len(large) - 1, colors
