"""The reviewer's pages in a real Chromium (issue 27 items 5-9): Previous/Next and the actions on
screen on the phone, the progress page on the phone with review counts, a crop fixed after a
return with its note and its points then and now, the queue going on after an Edit, and logins
landing by role with no crop claimed on the way.

One server and store for the module; the tests run in file order and each leaves the crops it
uses as the next one expects (named in each test).
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from typing import Any
from urllib.parse import quote

import pytest
from api_users import User
from browser_fixtures import SECRET, LiveServer, new_page
from pipeline_data import put_crop

from app import create_app
from app.auth import add_user
from conedata import synth
from conedata.layout import CLAIMS, annotation_key, image_key
from conedata.schema import parse_annotation
from conedata.storage import LocalStore

pytestmark = pytest.mark.browser
PHONE = {"viewport": (390, 844), "has_touch": True, "is_mobile": True}
TABLET = {"viewport": (820, 1180), "has_touch": True, "is_mobile": True}
LAPTOP = {"viewport": (1366, 768)}
NOTE = "base_right is off the cone"


class Team:
    """The module's server, its store and crops, and which crop is the fixed one."""

    def __init__(self, srv: LiveServer, store: LocalStore, crops: list[synth.SynthCrop],
                 fixed: synth.SynthCrop) -> None:
        self.srv, self.store, self.crops, self.fixed = srv, store, crops, fixed
        self.state: dict[str, Any] = {}  # a user's cookies once logged in

    def ann(self, crop: synth.SynthCrop) -> Any:
        return parse_annotation(self.store.get(annotation_key(crop.name))[0])

    def claims(self) -> list[str]:
        return sorted(self.store.list(CLAIMS))


@pytest.fixture(scope="module")
def team(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Team]:
    """Seven crops labelled (lara five, lena two), one to label; rita returned lara's first one
    and lara fixed it, moving point 6 three pixels left."""
    root = tmp_path_factory.mktemp("review_ui")
    store = LocalStore(root / "store")
    crops = sorted(synth.generate(8, seed=31), key=lambda c: c.name)
    for i, c in enumerate(crops[:7]):
        put_crop(store, c, labeler="lena" if i >= 5 else "lara", revision=1)
    store.put(image_key(crops[7].name), crops[7].data)
    users = root / "users.json"
    for name, role in (("lara", "labeler"), ("lena", "labeler"), ("rita", "reviewer"),
                       ("adam", "admin")):
        add_user(users, name, f"{name}-password", role)
    app = create_app({"STORE": store, "USERS_FILE": str(users), "SECRET_KEY": SECRET})
    fixed = crops[0]
    rita, lara = User(app, "rita"), User(app, "lara")
    r = rita.review(image_key(fixed.name), {"state": "returned", "note": NOTE},
                    rita.get(image_key(fixed.name)).headers["ETag"])
    assert r.status_code == 200, r.json
    got = lara.next()
    assert got.json["image"] == image_key(fixed.name) and got.json["returned"]["note"] == NOTE
    a = got.json["annotation"]
    points = [*a["keypoints"][:5], [a["keypoints"][5][0] - 3.0, a["keypoints"][5][1]]]
    body = {"status": "labeled", "keypoints": points, "visibility": a["visibility"],
            "color": a["color"]}
    assert lara.put(image_key(fixed.name), body,
                    **{"If-Match": f'"{got.json["etag"]}"'}).status_code == 200
    assert not list(store.list(CLAIMS))
    srv = LiveServer(app)
    srv.start()
    yield Team(srv, store, crops, fixed)
    srv.stop()


def page_at(browser: Any, team: Team, name: str, path: str, device: dict[str, Any]) -> Any:
    """`path` as `name` on `device`: through the login form once, then with its cookie."""
    ctx = {k: v for k, v in device.items() if k != "viewport"}
    if name in team.state:
        page = new_page(browser, *device["viewport"], storage_state=team.state[name], **ctx)
        page.goto(team.srv.url + path)
        return page
    page = new_page(browser, *device["viewport"], **ctx)
    page.goto(f"{team.srv.url}/login?next={quote(path)}")
    page.fill("input[name=username]", name)
    page.fill("input[name=password]", f"{name}-password")
    page.click("form button")
    page.wait_for_url(lambda url: "/login" not in url)
    team.state[name] = page.context.storage_state()
    return page


def test_without_logins_the_review_page_asks_the_name_itself(browser: Any, team: Team) -> None:
    """Item 9 on a no-auth server: the review page asks for the name where it is, instead of
    sending the person to the label page (which claims crops once it has a name)."""
    srv = LiveServer(create_app({"STORE": team.store, "NO_AUTH": True, "SECRET_KEY": SECRET}))
    srv.start()
    try:
        page = new_page(browser, *LAPTOP["viewport"])
        page.goto(srv.url + "/review?mode=queue")
        page.fill("#ask-name-input", "rosa")
        page.click("#ask-name-form button")
        page.wait_for_selector("#rq-inner img")
        assert "/review" in page.url and page.inner_text("#who").startswith("rosa")
        assert team.claims() == []
        assert not page.errors
        page.context.close()
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def phone(browser: Any, team: Team) -> Iterator[Any]:
    """rita's review queue on the phone, shared by the phone tests of the queue."""
    page = page_at(browser, team, "rita", "/review?mode=queue", PHONE)
    yield page
    page.context.close()


def shown(page: Any, name: str) -> None:
    page.wait_for_function("(n) => document.getElementById('rq-name').textContent === n",
                           arg=name, timeout=5000)


def on_screen(page: Any, selector: str) -> bool:
    box = page.locator(selector).bounding_box()
    w, h = page.viewport_size["width"], page.viewport_size["height"]
    return bool(box) and box["x"] >= 0 and box["y"] >= 0 and \
        box["x"] + box["width"] <= w and box["y"] + box["height"] <= h


def test_logins_land_by_role_and_no_page_claims_a_crop(browser: Any, team: Team) -> None:
    """Item 9: a reviewer lands on the review page (an admin too, and a labeler on the label
    page: test_sessions), and the review page claims no crop."""
    page = new_page(browser, *LAPTOP["viewport"])
    page.goto(team.srv.url + "/")
    page.wait_for_url("**/login")
    page.fill("input[name=username]", "rita")
    page.fill("input[name=password]", "rita-password")
    page.click("form button")
    page.wait_for_url("**/review*")
    page.wait_for_selector(".grid .card")
    assert team.claims() == []
    assert not page.errors
    team.state["rita"] = page.context.storage_state()
    page.context.close()


def test_the_queue_steps_by_buttons_with_the_actions_on_screen(phone: Any, team: Team) -> None:
    """Item 5: Previous and Next buttons, tapped on the phone; Accept, Return and Edit on
    screen without scrolling (the laptop clicks them in the Edit test below)."""
    names = [c.name for c in team.crops[:7]]
    shown(phone, names[0])
    for sel in ("#rq-accept", "#rq-return", "#rq-edit", "#rq-prev", "#rq-next"):
        assert on_screen(phone, sel), (sel, phone.locator(sel).bounding_box())
    assert phone.locator("#rq-prev").is_disabled()
    phone.tap("#rq-next")
    shown(phone, names[1])
    phone.tap("#rq-next")
    shown(phone, names[2])
    phone.tap("#rq-prev")
    shown(phone, names[1])
    assert on_screen(phone, "#rq-accept") and "at=" in phone.url
    assert not phone.errors


def test_a_fixed_crop_shows_its_return_and_its_points_then_and_now(phone: Any,
                                                                    team: Team) -> None:
    """Item 7: the fixed crop is under 'fixed after a return' (and 'ever returned'), with the
    note, who returned it, rings at the points returned and what moved; the grid marks it."""
    page = phone
    page.select_option("select[name=review]", "fixed")
    shown(page, team.fixed.name)
    assert page.inner_text("#count") == "1 crop"
    fix = page.inner_text("#rq-fix")
    assert "Returned by rita" in fix and NOTE in fix and "Fixed by lara" in fix
    assert "Moved: 6 base right 3.0 px" in fix
    assert "fixed after a return" in page.inner_text("#rq-facts")
    assert page.locator("#rq-inner svg .pt-before").count() == 6
    assert page.locator("#rq-inner svg line.moved").count() == 1
    assert on_screen(page, "#rq-accept")
    page.select_option("select[name=review]", "was_returned")
    page.wait_for_function("() => document.getElementById('count').textContent === '1 crop'")
    page.click("#mode-grid")
    page.wait_for_selector(".card .pill.fixed")
    page.select_option("select[name=review]", "returned")  # returned now, waiting for a fix
    page.wait_for_function("() => document.getElementById('count').textContent === '0 crops'")
    assert not page.errors


def test_after_an_edit_the_queue_goes_on_from_the_crop_edited(browser: Any, team: Team) -> None:
    """Item 8: rita accepts the first crop, steps to the third, edits it; the save brings her
    back to that crop (not the start of the queue), and the edit claimed no other crop."""
    page = page_at(browser, team, "rita", "/review?mode=queue&labeler=lara", LAPTOP)
    names = [c.name for c in team.crops[:5]]  # lara's, the fixed one first
    shown(page, names[0])
    page.keyboard.press("a")  # accepted: it leaves the not-reviewed queue
    shown(page, names[1])
    page.click("#rq-next")
    shown(page, names[2])
    page.keyboard.press("e")
    page.wait_for_url("**/label?image=*")
    assert "return=" in page.url
    page.wait_for_function("() => window.__labeler && window.__labeler.crop &&"
                           " window.__labeler.crop.width")
    edited = next(c for c in team.crops if c.name == names[2])
    page.keyboard.press("Enter")  # she saves it as it is shown
    page.wait_for_url(re.compile(r".*/review\?.*"))
    shown(page, names[2])
    assert team.ann(edited).edited_by == "rita" and team.ann(edited).labeler == "lara"
    assert "2 of" in page.inner_text("#rq-pos")  # the accepted one left the queue
    page.click("#rq-prev")
    shown(page, names[1])
    time.sleep(0.2)
    assert team.claims() == []  # the edit held its crop only while she saved it
    assert not page.errors
    page.context.close()


def test_the_progress_page_on_the_phone_shows_every_figure_and_review_counts(
        phone: Any, team: Team) -> None:
    """Item 6: on the phone no labeler's figure is cut off; the review counts per labeler and
    overall; the keypoint columns are named alike in the precision and pre-label tables."""
    page = phone
    page.goto(team.srv.url + "/progress")
    page.wait_for_selector("#labelers tbody tr td a")
    cells = page.locator("#labelers tbody td")
    for i in range(cells.count()):
        box = cells.nth(i).bounding_box()
        assert box["x"] >= 0 and box["x"] + box["width"] <= 390, (i, box)
    rows = {r["labeler"]: r for r in page.evaluate(
        "() => [...document.querySelectorAll('#labelers tbody tr')].map((tr) =>"
        " Object.fromEntries([...tr.cells].map((td, i) => [i ? td.dataset.label : 'labeler',"
        " td.textContent])))")}
    lara = rows["lara"]
    accepted = sum(1 for c in team.crops[:5] if (a := team.ann(c)).review and
                   a.review.state == "accepted")
    assert lara["Accepted"] == str(accepted) and lara["Returned"] == "0"
    assert lara["Awaiting review"] == str(5 - accepted) and rows["lena"]["Awaiting review"] == "2"
    assert page.inner_text("[data-k='review.awaiting']") == str(7 - accepted)
    heads = [page.evaluate(f"() => [...document.querySelectorAll('#{t} th.kp')]"
                           ".map((th) => th.textContent)") for t in ("agreement", "prelabels")]
    assert heads[0] == heads[1] and heads[0][0] == "1 bL" and heads[0][5] == "6 bR"
    width = page.evaluate("() => document.querySelector('.progress-page').scrollWidth")
    assert width <= 390  # the page itself never scrolls sideways
    assert not page.errors

