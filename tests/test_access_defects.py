"""Access that should be gone stays gone (issue 24 items 1, 3, 4): a removed user's cookie never
works again, a reviewer does not accept her own labeling, and the login throttle counts every
concurrent guess and cannot be used to lock someone else out."""

from __future__ import annotations

import json
import threading
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

import pytest
import requests
from api_users import User, team_app
from click.testing import CliRunner
from pipeline_data import put_crop
from test_claims import serve

from app import create_app, throttle
from app.auth import add_user
from cli import main
from conedata import synth
from conedata.layout import image_key
from conedata.storage import LocalStore

SECRET = "access-defects-secret-0123456789ab"


def _login(app: Any, name: str, password: str) -> tuple[Any, Any]:
    c = app.test_client()
    token = c.get("/api/session").json["csrf_token"]
    r = c.post("/api/session", json={"labeler": name, "password": password},
               headers={"X-CSRF-Token": token})
    return c, r


def _who(app: Any, cookie: str) -> Any:
    c = app.test_client()
    c.set_cookie("conedata_session", cookie)
    return c.get("/api/session").json


# --- item 1: a removed user's sessions never come back ----------------------------------------


@pytest.mark.parametrize("old_file", [False, True], ids=["epoch", "file-from-before-epochs"])
def test_a_cookie_made_before_a_removal_never_works_again(tmp_path: Path, old_file: bool) -> None:
    users = tmp_path / "users.json"
    add_user(users, "gone", "labeler-pass", "labeler")
    add_user(users, "rita", "reviewer-pass", "reviewer")
    if old_file:  # a users file written before epochs: its sessions go on working until...
        data = json.loads(users.read_text())
        for user in data["users"].values():
            user.pop("epoch", None)
        users.write_text(json.dumps(data))
    store = LocalStore(tmp_path / "store")
    crop = next(iter(synth.generate(1, seed=3)))
    put_crop(store, crop, labeler="lara")
    app = create_app({"STORE": store, "USERS_FILE": str(users), "SECRET_KEY": SECRET})
    c, r = _login(app, "gone", "labeler-pass")
    assert r.status_code == 200
    cookie, token = c.get_cookie("conedata_session").value, r.json["csrf_token"]
    assert _who(app, cookie)["labeler"] == "gone"
    runner = CliRunner()
    r = runner.invoke(main, ["users", "remove", "gone", "--users", str(users)])
    assert r.exit_code == 0, r.output
    assert _who(app, cookie)["labeler"] is None
    # ...the name is removed and added again, with another role and even the same password.
    r = runner.invoke(main, ["users", "add", "gone", "--role", "reviewer", "--users", str(users),
                             "--password", "labeler-pass"])
    assert r.exit_code == 0 and "added gone" in r.output, r.output
    assert _who(app, cookie)["labeler"] is None and _who(app, cookie)["role"] is None
    # Nor does it open the API, for the old role or the new one.
    old = app.test_client()
    old.set_cookie("conedata_session", cookie)
    assert old.get(f"/api/annotations/{image_key(crop.name)}").status_code == 401
    r = old.post(f"/api/reviews/{image_key(crop.name)}", json={"state": "accepted"},
                 headers={"X-CSRF-Token": token, "If-Match": "x"})
    assert r.status_code == 401
    # Another process (a second worker) reading the same file agrees.
    other = create_app({"STORE": store, "USERS_FILE": str(users), "SECRET_KEY": SECRET})
    assert _who(other, cookie)["labeler"] is None
    # The new holder of the name logs in as usual, and other users' sessions were never touched.
    c, r = _login(app, "gone", "labeler-pass")
    assert r.status_code == 200 and r.json["role"] == "reviewer"
    assert _who(app, c.get_cookie("conedata_session").value)["role"] == "reviewer"
    rita, r = _login(app, "rita", "reviewer-pass")
    runner.invoke(main, ["users", "add", "gone", "--role", "labeler", "--users", str(users),
                         "--password", "labeler-pass"])  # an update: sessions end as before
    assert _who(app, c.get_cookie("conedata_session").value)["labeler"] is None
    assert _who(app, rita.get_cookie("conedata_session").value)["labeler"] == "rita"


# --- item 3: no accepting one's own labeling ----------------------------------------------------


@pytest.fixture
def review_app(local_store: LocalStore, tmp_path: Path) -> tuple[Any, list[synth.SynthCrop]]:
    crops = list(synth.generate(3, seed=21))
    put_crop(local_store, crops[0], labeler="lara")
    for c in crops[1:]:
        local_store.put(image_key(c.name), c.data)
    app = team_app(local_store, tmp_path)
    add_user(tmp_path / "users.json", "rosa", "rosa-password", "reviewer")
    add_user(tmp_path / "users.json", "ada", "ada-password", "admin")
    return app, crops


def _label_one(user: User) -> str:
    """`user` takes the next crop from the queue and labels it; its image key."""
    r = user.next()
    assert r.status_code == 200, r.json
    image = r.json["image"]
    crop = next(c for c in synth.generate(3, seed=21) if image_key(c.name) == image)
    body = {"status": "labeled", "color": crop.color, "visibility": list(crop.visibility),
            "keypoints": [[round(x, 3), round(y, 3)] for x, y in crop.keypoints]}
    r = user.put(image, body, **{"If-None-Match": "*"})
    assert r.status_code == 201, r.json
    return image


def test_a_reviewer_cannot_accept_her_own_labeling(review_app: Any) -> None:
    app, crops = review_app
    rita, rosa, ada = User(app, "rita"), User(app, "rosa"), User(app, "ada")
    mine = _label_one(rita)
    etag = rita.get(mine).headers["ETag"]
    r = rita.review(mine, {"state": "accepted"}, etag)
    assert r.status_code == 403, r.json
    assert r.json["message"] == (f"{mine} was labelled by rita: another reviewer must accept it "
                                 "(review is a second pair of eyes)")
    assert rita.get(mine).headers["ETag"] == etag and rita.get(mine).json["review"] is None
    # Nor may an admin accept hers.
    own = _label_one(ada)
    r = ada.review(own, {"state": "accepted"}, ada.get(own).headers["ETag"])
    assert r.status_code == 403 and "labelled by ada" in r.json["message"]
    # A second reviewer may; and sending one's own crop back (to oneself) is harmless.
    r = rosa.review(mine, {"state": "accepted"}, etag)
    assert r.status_code == 200 and r.json["annotation"]["review"]["by"] == "rosa"
    r = ada.review(own, {"state": "returned", "note": "base points too high"},
                   ada.get(own).headers["ETag"])
    assert r.status_code == 200
    # A crop someone else labelled and the reviewer only corrected stays hers to accept.
    lara_crop = image_key(crops[0].name)
    shown = rita.get(lara_crop)
    body = {k: shown.json[k] for k in ("status", "color", "visibility", "keypoints")}
    body["keypoints"][0][0] += 1.0
    r = rita.put(lara_crop, body, **{"If-Match": shown.headers["ETag"]})
    assert r.status_code == 200 and r.json["annotation"]["labeler"] == "lara"
    r = rita.review(lara_crop, {"state": "accepted"}, r.headers["ETag"])
    assert r.status_code == 200, r.json


# --- item 4: the login throttle, on a real server -------------------------------------------------


def serve_users(store: Path, users: Path) -> AbstractContextManager[str]:
    """`conedata serve --users --behind-proxy` (the tests tell each client's address in
    X-Forwarded-For, as a proxy would)."""
    return serve(str(store), auth=("--users", str(users), "--behind-proxy"))


class Client:
    """One browser behind the proxy at `address`. The cookie is Secure (behind a TLS proxy), so
    it is sent by hand over this plain-HTTP loopback."""

    def __init__(self, url: str, address: str) -> None:
        self.url, self.address = url, address
        self.s = requests.Session()
        r = self.s.get(url + "/api/session", headers=self._headers(), timeout=30)
        self.cookie = r.cookies["conedata_session"]
        self.token = r.json()["csrf_token"]

    def _headers(self) -> dict[str, str]:
        return {"X-Forwarded-For": self.address, "X-Forwarded-Proto": "https"}

    def login(self, name: str, password: str) -> int:
        r = self.s.post(self.url + "/api/session", json={"labeler": name, "password": password},
                        headers={**self._headers(), "X-CSRF-Token": self.token,
                                 "Cookie": f"conedata_session={self.cookie}"}, timeout=60)
        return r.status_code


@pytest.fixture(scope="module")
def login_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    tmp = tmp_path_factory.mktemp("logins")
    users = tmp / "users.json"
    add_user(users, "lara", "labeler-pass", "labeler")
    add_user(users, "lena", "labeler-pass", "labeler")
    crop = next(iter(synth.generate(1, seed=4)))
    LocalStore(tmp / "store").put(image_key(crop.name), crop.data)
    with serve_users(tmp / "store", users) as url:
        yield url


def _guess_at_once(url: str, name: str, address: str, n: int) -> Counter[int]:
    """`n` wrong passwords for `name` from `address`, all sent at the same moment."""
    clients = [Client(url, address) for _ in range(n)]
    start = threading.Barrier(n)

    def guess(c: Client) -> int:
        start.wait()
        return c.login(name, "wrong-pass")

    with ThreadPoolExecutor(n) as pool:
        return Counter(pool.map(guess, clients))


def test_concurrent_guesses_are_each_counted_before_they_are_checked(login_server: str) -> None:
    got = _guess_at_once(login_server, "lena", "203.0.113.5", 40)
    # Exactly the limit was checked (401); every other guess waited (429) without a check.
    assert got == Counter({401: throttle.NAME_LIMIT, 429: 40 - throttle.NAME_LIMIT}), got
    # The name's right password from that address waits too, but not from lena's own.
    assert Client(login_server, "203.0.113.5").login("lena", "labeler-pass") == 429
    assert Client(login_server, "198.51.100.20").login("lena", "labeler-pass") == 200


def test_a_stranger_cannot_lock_a_labeler_out(login_server: str) -> None:
    # A stranger spreads guesses over many names from one address: the address waits...
    stranger = "203.0.113.77"
    got = Counter(Client(login_server, stranger).login(name, "wrong-pass")
                  for name in ["lara"] * throttle.NAME_LIMIT
                  + [f"guess{i}" for i in range(throttle.ADDRESS_LIMIT)])
    assert got == Counter({401: throttle.ADDRESS_LIMIT, 429: throttle.NAME_LIMIT}), got
    assert Client(login_server, stranger).login("lara", "labeler-pass") == 429
    # ...while lara, from her own address, logs in at once, and her mistypes are her own count.
    home = "198.51.100.7"
    assert Client(login_server, home).login("lara", "labeler-pass") == 200
    assert [Client(login_server, home).login("lara", "wrong-pass")
            for _ in range(throttle.NAME_LIMIT + 1)] == [401] * throttle.NAME_LIMIT + [429]
