"""The labeling page in a real Chromium (Playwright) against a real server on a free port."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest
from browser_fixtures import (
    LiveServer,
    click_image,
    crop_of,
    image_point,
    open_page,
    screen_point,
    wait_crop,
    wait_saved,
)

from conedata import synth
from conedata.layout import annotation_key, image_key
from conedata.schema import parse_annotation
from conedata.storage import LocalStore

pytestmark = pytest.mark.browser

SHOTS = Path("/tmp")


def assert_close(got: Any, want: Any, tol: float = 0.25) -> None:
    for (gx, gy), (wx, wy) in zip(got, want, strict=True):
        assert abs(gx - wx) <= tol and abs(gy - wy) <= tol, (got, want)


@pytest.mark.parametrize("viewport, zoom_keys", [((1280, 800), ""), ((760, 560), "-")],
                         ids=["fit-large", "zoomed-small-window"])
def test_six_clicks_save_exact_coordinates(browser: Any, server: LiveServer, page_store: LocalStore,
                                           crops: list[synth.SynthCrop], viewport: Any,
                                           zoom_keys: str) -> None:
    page = open_page(browser, server, width=viewport[0], height=viewport[1])
    image = wait_crop(page)
    crop = crop_of(crops, image)
    for k in zoom_keys:
        page.keyboard.press(k)
    scale = page.evaluate("() => window.__labeler.scale")
    hit = []
    for i, (x, y) in enumerate(crop.keypoints):
        hit.append(click_image(page, crop, x, y))
        if i == 2:
            page.mouse.move(*screen_point(page, crop, *crop.keypoints[3]))
            page.screenshot(path=str(SHOTS / f"label_{viewport[0]}_three_points.png"))
    ann = wait_saved(page_store, image)
    assert ann.status == "labeled" and ann.labeler == "masha"
    assert_close(ann.keypoints, hit)  # exactly where the clicks landed, at this zoom
    assert_close(ann.keypoints, crop.keypoints, tol=0.5 / scale + 0.25)
    assert any(x != int(x) for x, _ in ann.keypoints)  # floats, never rounded
    assert ann.visibility == [2] * 6
    assert ann.color == crop.color or ann.color in ("orange_cone", "unknown_cone")
    # The sixth click saved and the next crop is up.
    assert wait_crop(page, other_than=image) != image
    page.screenshot(path=str(SHOTS / f"label_{viewport[0]}_next.png"))
    assert not page.errors


def test_drag_undo_redo_nudge(browser: Any, server: LiveServer, crops: list[synth.SynthCrop]) -> None:
    page = open_page(browser, server)
    crop = crop_of(crops, wait_crop(page))
    pts = crop.keypoints
    click_image(page, crop, *pts[0])
    click_image(page, crop, *pts[1])
    before = page.evaluate("() => window.__labeler.points[1]")
    # Drag point 1 two pixels to the left.
    sx, sy = screen_point(page, crop, before["x"], before["y"])
    tx, ty = screen_point(page, crop, before["x"] - 2, before["y"] + 1)
    page.mouse.move(sx, sy)
    page.mouse.down()
    page.mouse.move((sx + tx) / 2, (sy + ty) / 2)
    page.mouse.move(tx, ty)
    page.mouse.up()
    moved = page.evaluate("() => window.__labeler.points[1]")
    want = image_point(page, crop, tx, ty)
    assert abs(moved["x"] - want[0]) < 0.25 and abs(moved["y"] - want[1]) < 0.25
    assert page.evaluate("() => window.__labeler.points[2]") is None  # a drag places nothing
    page.keyboard.press("z")
    assert page.evaluate("() => window.__labeler.points[1]") == before
    page.keyboard.press("Shift+Z")
    assert page.evaluate("() => window.__labeler.points[1]") == moved
    # Select point 2 (key "2" = index 1) and nudge it by a quarter pixel each way.
    page.keyboard.press("2")
    page.keyboard.press("ArrowRight")
    page.keyboard.press("ArrowDown")
    nudged = page.evaluate("() => window.__labeler.points[1]")
    assert nudged["x"] == pytest.approx(moved["x"] + 0.25)
    assert nudged["y"] == pytest.approx(moved["y"] + 0.25)
    page.keyboard.press("z")
    page.keyboard.press("z")
    assert page.evaluate("() => window.__labeler.points[1]") == moved
    # Undo back past the first click: nothing placed.
    for _ in range(3):
        page.keyboard.press("z")
    assert page.evaluate("() => window.__labeler.points.filter(Boolean).length") == 0
    assert not page.errors


def test_occluded_and_not_in_crop(browser: Any, server: LiveServer, page_store: LocalStore,
                                  crops: list[synth.SynthCrop]) -> None:
    page = open_page(browser, server)
    image = wait_crop(page)
    crop = crop_of(crops, image)
    pts = crop.keypoints
    page.keyboard.down("Shift")
    click_image(page, crop, *pts[0])
    page.keyboard.up("Shift")
    page.keyboard.press("x")
    for p in pts[2:]:
        click_image(page, crop, *p)
    ann = wait_saved(page_store, image)
    assert ann.visibility == [1, 0, 2, 2, 2, 2]
    assert ann.keypoints[1] == (0.0, 0.0)
    assert_close(ann.keypoints[:1], pts[:1], tol=0.5)


def test_reject_by_keys_and_skip(browser: Any, server: LiveServer, page_store: LocalStore) -> None:
    page = open_page(browser, server)
    image = wait_crop(page)
    page.keyboard.press("r")
    assert page.locator("#banner").is_visible()
    page.screenshot(path=str(SHOTS / "label_reject.png"))
    page.keyboard.press("5")
    ann = wait_saved(page_store, image)
    assert ann.status == "rejected" and ann.reject_reason == "blurry" and ann.keypoints is None
    second = wait_crop(page, other_than=image)
    page.keyboard.press("s")  # skip: released, no annotation
    wait_crop(page, other_than=second)
    deadline = time.monotonic() + 5
    while page_store.etag(f"claims/{second.split('/')[-1]}.json") and time.monotonic() < deadline:
        time.sleep(0.05)
    assert page_store.etag(f"claims/{second.split('/')[-1]}.json") is None
    assert page_store.etag(annotation_key(second)) is None


def test_swapped_points_are_red_and_need_a_key(browser: Any, server: LiveServer,
                                               page_store: LocalStore,
                                               crops: list[synth.SynthCrop]) -> None:
    page = open_page(browser, server)
    image = wait_crop(page)
    crop = crop_of(crops, image)
    for x, y in crop.keypoints[::-1]:  # right side first: a left/right swap
        click_image(page, crop, x, y)
    page.wait_for_selector("#banner:not([hidden])")
    assert "swapped" in page.inner_text("#banner")
    assert page.locator("#overlay .pt-warn").count() >= 2
    assert page.locator("#overlay line.warn").count() >= 1
    page.screenshot(path=str(SHOTS / "label_swap_warning.png"))
    time.sleep(0.3)
    assert page_store.etag(annotation_key(image)) is None  # not saved silently
    page.keyboard.press("f")  # flip left/right, then save
    ann = wait_saved(page_store, image)
    assert_close(ann.keypoints, crop.keypoints, tol=0.5)
    assert not page.errors


def test_outbox_survives_server_restart(browser: Any, server: LiveServer, page_store: LocalStore,
                                        crops: list[synth.SynthCrop]) -> None:
    page = open_page(browser, server)
    first = wait_crop(page)
    page.wait_for_function("() => window.__labeler.queue.length >= 2")
    server.stop()
    done = []
    image = first
    for _ in range(2):
        crop = crop_of(crops, image)
        for x, y in crop.keypoints:
            click_image(page, crop, x, y)
        done.append(image)
        image = wait_crop(page, other_than=image)
    page.wait_for_function("() => document.getElementById('pending').textContent === '2 pending'")
    assert page.locator("#pending").is_visible()
    page.wait_for_selector("#offline:not([hidden])")
    page.screenshot(path=str(SHOTS / "label_offline.png"))
    outbox = json.loads(page.evaluate("() => localStorage.getItem('conedata.outbox.v1')"))
    assert [i["image"] for i in outbox] == done
    assert all(page_store.etag(annotation_key(i)) is None for i in done)
    server.start()  # same port
    for i in done:
        ann = wait_saved(page_store, i, timeout=20)
        assert_close(ann.keypoints, crop_of(crops, i).keypoints, tol=0.5)
    page.wait_for_selector("#pending", state="hidden", timeout=10000)
    assert page.evaluate("() => localStorage.getItem('conedata.outbox.v1')") == "[]"


def test_conflict_dialog_keep_mine_and_take_theirs(browser: Any, server: LiveServer,
                                                   page_store: LocalStore,
                                                   crops: list[synth.SynthCrop]) -> None:
    crop = crops[0]
    image = image_key(crop.name)
    base = {"schema_version": 1, "image": image, "width": crop.width, "height": crop.height,
            "status": "labeled", "keypoints": crop.keypoints, "visibility": crop.visibility,
            "color": crop.color, "labeler": "ann", "revision": 1}
    page_store.put(annotation_key(crop.name), parse_annotation(base).to_json())
    for choice in ("keep", "take"):
        page = open_page(browser, server, path=f"/label?image={image}")
        assert page.evaluate("() => window.__labeler.crop.etag")
        # A reviewer saves a rejection meanwhile.
        rev = parse_annotation(page_store.get(annotation_key(crop.name))[0]).revision
        theirs = {**base, "status": "rejected", "keypoints": None, "visibility": None,
                  "reject_reason": "occluded", "labeler": "rita", "revision": rev + 1}
        page_store.put(annotation_key(crop.name), parse_annotation(theirs).to_json())
        page.keyboard.press("1")
        page.keyboard.press("ArrowLeft")
        page.keyboard.press("Enter")
        page.wait_for_selector("#conflict:not([hidden])")
        assert "rita" in page.inner_text("#conflict")
        page.screenshot(path=str(SHOTS / f"label_conflict_{choice}.png"))
        page.keyboard.press("k" if choice == "keep" else "t")
        page.wait_for_selector("#conflict", state="hidden")
        if choice == "keep":
            ann = wait_saved(page_store, image, revision=rev + 2)
            # masha (a reviewer: no-auth users are) edits rita's crop: it stays rita's work.
            assert ann.status == "labeled" and (ann.labeler, ann.edited_by) == ("rita", "masha")
            assert ann.keypoints[0][0] == pytest.approx(crop.keypoints[0][0] - 0.25)
        else:
            time.sleep(0.5)
            ann = parse_annotation(page_store.get(annotation_key(crop.name))[0])
            assert ann.status == "rejected" and ann.labeler == "rita"
        page.context.close()


def test_review_and_progress_pages(browser: Any, server: LiveServer, page_store: LocalStore,
                                   crops: list[synth.SynthCrop]) -> None:
    for c in crops[:3]:
        ann = {"schema_version": 1, "image": image_key(c.name), "width": c.width,
               "height": c.height, "status": "labeled", "keypoints": c.keypoints,
               "visibility": c.visibility, "color": c.color, "labeler": "ann"}
        page_store.put(annotation_key(c.name), parse_annotation(ann).to_json())
    rej = {"schema_version": 1, "status": "rejected", "reject_reason": "blurry",
           "labeler": "<script>alert(1)</script>"}
    page_store.put(annotation_key(crops[3].name), parse_annotation(rej).to_json())
    page = open_page(browser, server)
    page.goto(server.url + "/review")
    page.wait_for_selector(".grid .card")
    assert page.locator(".grid .card").count() == 4
    assert page.locator(".grid .card svg circle.pt").count() == 18
    assert "<script>alert(1)</script>" in page.inner_text(".grid")  # shown as text, escaped
    page.screenshot(path=str(SHOTS / "review.png"), full_page=True)
    page.select_option("select[name=status]", "rejected")
    page.wait_for_function("() => document.querySelectorAll('.grid .card').length === 1")
    page.click(".grid .card")
    page.wait_for_url("**/label?image=*")
    assert wait_crop(page) == image_key(crops[3].name)
    page.goto(server.url + "/progress")
    page.wait_for_function("() => document.querySelector('[data-k=total]').textContent === '6'")
    assert page.inner_text("[data-k=labeled]") == "3"
    assert page.locator("#labelers tbody tr").count() == 2
    page.screenshot(path=str(SHOTS / "progress.png"), full_page=True)
    assert not page.errors


def test_colour_key_and_back_to_fix_the_last_crop(browser: Any, server: LiveServer,
                                                  page_store: LocalStore,
                                                  crops: list[synth.SynthCrop]) -> None:
    page = open_page(browser, server)
    image = wait_crop(page)
    crop = crop_of(crops, image)
    tpl = page.evaluate("() => window.__labeler.tpl.cone_colors")
    before = page.evaluate("() => window.__labeler.color")
    page.keyboard.press("c")
    want = tpl[(tpl.index(before) + 1) % len(tpl)]
    assert page.inner_text("#color") == want.replace("_", " ")
    for x, y in crop.keypoints:
        click_image(page, crop, x, y)
    ann = wait_saved(page_store, image)
    assert ann.color == want
    wait_crop(page, other_than=image)
    page.keyboard.press("b")  # back to the crop just saved
    page.wait_for_function("(img) => window.__labeler.crop.image === img && "
                           "window.__labeler.crop.mode === 'edit'", arg=image)
    page.wait_for_function("() => window.__labeler.points.every(Boolean)")
    page.keyboard.press("1")
    page.keyboard.press("ArrowUp")
    page.keyboard.press("Enter")
    fixed = wait_saved(page_store, image, revision=2)
    assert fixed.keypoints[0][1] == pytest.approx(ann.keypoints[0][1] - 0.25)
    assert fixed.keypoints[1:] == ann.keypoints[1:]
    assert not page.errors
