"""The review queue and the returned crop's round trip in a real Chromium, with logins and roles."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from browser_fixtures import LiveServer, log_in
from pipeline_data import annotation, put_crop

from app.auth import add_user
from conedata import synth
from conedata.labels import gold, overlap
from conedata.layout import annotation_key, gold_key, image_key
from conedata.schema import parse_annotation
from conedata.storage import LocalStore

pytestmark = pytest.mark.browser
SHOTS = Path("/tmp/shots/quality")
VIEWPORTS = {"laptop": (1366, 768), "tablet": (820, 1180)}


@pytest.fixture
def crops() -> list[synth.SynthCrop]:
    return list(synth.generate(5, seed=21))


@pytest.fixture
def page_store(tmp_path: Path, crops: list[synth.SynthCrop]) -> LocalStore:
    """Three crops labelled by lara, one by lena, one left to label."""
    st = LocalStore(tmp_path / "store")
    for i, c in enumerate(crops[:4]):
        put_crop(st, c, labeler="lena" if i == 3 else "lara", revision=1)
    st.put(image_key(crops[4].name), crops[4].data)
    return st


@pytest.fixture
def server(page_store: LocalStore, tmp_path: Path,
           live_server: Callable[[dict[str, Any]], LiveServer]) -> LiveServer:
    """The app on `page_store` behind logins: lara and lena label, rita reviews."""
    users = tmp_path / "users.json"
    for name, role in (("lara", "labeler"), ("lena", "labeler"), ("rita", "reviewer")):
        add_user(users, name, f"{name}-password", role)
    return live_server({"STORE": page_store, "USERS_FILE": str(users)})


def ann(store: LocalStore, crop: synth.SynthCrop) -> Any:
    return parse_annotation(store.get(annotation_key(crop.name))[0])


def wait_for(check: Any, timeout: float = 10.0) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = check()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError("timed out")


def shown(page: Any) -> str:
    return page.inner_text("#rq-name")  # type: ignore[no-any-return]


def test_queue_keys_accept_return_arrows_edit(browser: Any, server: LiveServer, page_store: LocalStore,
                                              crops: list[synth.SynthCrop]) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page = log_in(browser, server, "rita", "/review?mode=queue")
    page.wait_for_selector("#rq-inner svg circle.pt")
    order = sorted(c.name for c in crops[:4])
    assert shown(page) == order[0] and page.locator("#rq-inner svg circle.pt").count() == 6
    assert page.input_value("select[name=review]") == "none"
    page.screenshot(path=str(SHOTS / "review-queue-1366x768.png"))
    page.keyboard.press("a")
    page.wait_for_function(f"() => document.getElementById('rq-name').textContent === '{order[1]}'")
    first = next(c for c in crops if c.name == order[0])
    assert ann(page_store, first).review.state == "accepted" and ann(page_store, first).labeler == "lara"
    page.keyboard.press("r")
    page.wait_for_selector("#rq-note-input:focus")
    page.keyboard.type("stripe_top_left sits on the background")
    page.screenshot(path=str(SHOTS / "review-queue-return-1366x768.png"))
    page.keyboard.press("Enter")
    page.wait_for_function(f"() => document.getElementById('rq-name').textContent === '{order[2]}'")
    second = next(c for c in crops if c.name == order[1])
    got = ann(page_store, second).review
    assert got.state == "returned" and got.note == "stripe_top_left sits on the background"
    page.keyboard.press("ArrowLeft")
    page.wait_for_function(f"() => document.getElementById('rq-name').textContent === '{order[1]}'")
    assert "stripe_top_left sits on the background" in page.inner_text("#rq-note")
    page.keyboard.press("ArrowRight")
    page.keyboard.press("ArrowRight")
    page.wait_for_function(f"() => document.getElementById('rq-name').textContent === '{order[3]}'")
    page.keyboard.press("ArrowRight")  # past the last one: nothing left with these filters
    page.wait_for_selector("#rq-empty:not([hidden])")
    page.keyboard.press("ArrowLeft")
    page.keyboard.press("e")
    page.wait_for_url("**/label?image=*")
    assert image_key(order[3]) in page.url.replace("%2F", "/")
    assert not page.errors


def test_returned_crop_round_trip(browser: Any, server: LiveServer, page_store: LocalStore,
                                  crops: list[synth.SynthCrop]) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    target = sorted(crops[:3], key=lambda c: c.name)[0]  # lara's, first in the queue
    rita = log_in(browser, server, "rita", "/review?mode=queue")
    rita.wait_for_selector("#rq-inner svg circle.pt")
    assert shown(rita) == target.name
    rita.keyboard.press("r")
    rita.keyboard.type("base_right is off the cone")
    rita.keyboard.press("Enter")
    wait_for(lambda: ann(page_store, target).review is not None)

    lara = log_in(browser, server, "lara", "/label")
    lara.wait_for_function("() => window.__labeler && window.__labeler.crop && window.__labeler.crop.width")
    assert lara.evaluate("() => window.__labeler.crop.image") == image_key(target.name)
    lara.wait_for_selector("#review-note:not([hidden])")
    assert "base_right is off the cone" in lara.inner_text("#review-note")
    assert lara.locator("#overlay circle.pt").count() == 6  # her points, as they were
    lara.screenshot(path=str(SHOTS / "label-returned-1366x768.png"))
    lara.keyboard.press("Enter")  # she checks, fixes nothing more here, and saves
    fixed = wait_for(lambda: (a := ann(page_store, target)).revision == 3 and a)
    assert fixed.review is None and fixed.labeler == "lara" and fixed.edited_by is None

    rita.goto(f"{server.url}/review?mode=queue&review=none&labeler=lara")
    rita.wait_for_function(f"() => document.getElementById('rq-name').textContent === '{target.name}'")
    rita.keyboard.press("a")
    accepted = wait_for(lambda: (a := ann(page_store, target)).review is not None and a)
    assert accepted.review.state == "accepted" and accepted.labeler == "lara"
    assert not rita.errors and not lara.errors


def test_a_labeler_sees_another_labelers_crop_read_only(browser: Any, server: LiveServer,
                                                        page_store: LocalStore,
                                                        crops: list[synth.SynthCrop]) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    laras = crops[0]
    before = page_store.get(annotation_key(laras.name))[0]
    lena = log_in(browser, server, "lena", f"/label?image={image_key(laras.name)}")
    lena.wait_for_selector("#review-note:not([hidden])")
    assert "Read only" in lena.inner_text("#review-note")
    box = lena.locator("#crop").bounding_box()
    lena.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    lena.wait_for_selector("#toast:not([hidden])")
    assert "Read only" in lena.inner_text("#toast")
    lena.keyboard.press("Enter")
    lena.keyboard.press("r")
    lena.keyboard.press("1")
    time.sleep(0.5)
    assert page_store.get(annotation_key(laras.name))[0] == before  # nothing was sent, nothing lost
    assert lena.evaluate("() => JSON.parse(localStorage.getItem('conedata.outbox.v1') || '[]')"
                         ".length") == 0
    lena.screenshot(path=str(SHOTS / "label-read-only-1366x768.png"))
    lena.goto(f"{server.url}/review?mode=queue")
    lena.wait_for_selector("#rq-readonly:not([hidden])")
    assert lena.locator("#rq-actions").is_hidden()
    lena.keyboard.press("a")
    time.sleep(0.3)
    assert page_store.get(annotation_key(laras.name))[0] == before
    assert not lena.errors


@pytest.mark.parametrize("size", list(VIEWPORTS))
def test_review_pages_at_laptop_and_tablet_size(browser: Any, server: LiveServer, size: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    w, h = VIEWPORTS[size]
    page = log_in(browser, server, "rita", "/review?mode=queue", viewport=(w, h))
    page.wait_for_selector("#rq-inner svg circle.pt")
    img = page.locator("#rq-inner img").bounding_box()
    assert img["width"] >= 200 and img["x"] >= 0 and img["x"] + img["width"] <= w
    side = page.locator("#rq-accept").bounding_box()
    assert side["y"] + side["height"] <= h  # the actions are on screen without scrolling
    page.screenshot(path=str(SHOTS / f"review-queue-{w}x{h}.png"))
    page.click("#mode-grid")
    page.wait_for_selector(".grid .card")
    page.screenshot(path=str(SHOTS / f"review-grid-{w}x{h}.png"))
    assert not page.errors


@pytest.mark.parametrize("size", list(VIEWPORTS))
def test_progress_page_shows_precision_per_labeler(browser: Any, server: LiveServer,
                                                   page_store: LocalStore, crops: list[synth.SynthCrop],
                                                   size: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    g, o = crops[0], crops[1]
    page_store.put(gold_key(g.name), page_store.get(annotation_key(g.name))[0])  # lara's label is gold
    body = {k: v for k, v in annotation(g).items() if k in ("status", "visibility", "color")}
    body["keypoints"] = [[x + 3.0, y + 4.0] for x, y in annotation(g)["keypoints"]]
    gold.record_answer(page_store, g.name, body, labeler="lena", size=(g.width, g.height))
    second = dict(body, keypoints=[[x, y + 1.0] for x, y in annotation(o)["keypoints"]])
    overlap.record_second(page_store, o.name, second, labeler="lena", size=(o.width, o.height))
    w, h = VIEWPORTS[size]
    page = log_in(browser, server, "rita", "/progress", viewport=(w, h))
    page.wait_for_selector("#agreement tbody tr td a")
    rows = [r.split("\t") for r in page.inner_text("#agreement tbody").splitlines() if r.strip()]
    lena_gold = next(r for r in rows if r[0] == "lena" and r[1] == "gold")
    assert lena_gold[2] == "1" and lena_gold[3:9] == ["5.00"] * 6 and lena_gold[11] == "100 %"
    assert any(r[0] == "lara" and r[1] == "overlap" and r[9] == "1.00" for r in rows)
    assert page.locator("#agreement svg.kp-bars").count() == 3  # lena gold, both on overlap
    page.screenshot(path=str(SHOTS / f"progress-{w}x{h}.png"), full_page=True)
    assert not page.errors
