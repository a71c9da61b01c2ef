"""Sessions end when they should (logout, new password, removed user); wrong passwords are
throttled; cookies are Secure behind a TLS proxy (issue 16 items 7-9, issue 15 item 15)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from app import create_app, throttle
from app.auth import add_user
from app.serve import app_config
from cli import main
from conedata.storage import LocalStore

SECRET = "sessions-secret-0123456789abcdef"


@pytest.fixture
def users_file(tmp_path: Path) -> Path:
    path = tmp_path / "users.json"
    add_user(path, "lara", "labeler-pass", "labeler")
    add_user(path, "rita", "reviewer-pass", "reviewer")
    return path


def make_app(store: LocalStore, users: Path, **extra: Any) -> Any:
    return create_app({"STORE": store, "USERS_FILE": str(users), "SECRET_KEY": SECRET, **extra})


def login(app: Any, name: str, password: str, **environ: Any) -> tuple[Any, Any]:
    """A client and the answer to its login (JSON API)."""
    c = app.test_client()
    token = c.get("/api/session").json["csrf_token"]
    r = c.post("/api/session", json={"labeler": name, "password": password},
               headers={"X-CSRF-Token": token}, environ_base=environ)
    return c, r


def whoami(c: Any, cookie: str | None = None) -> str | None:
    if cookie is not None:
        c.set_cookie("conedata_session", cookie)
    return c.get("/api/session").json["labeler"]  # type: ignore[no-any-return]


def test_logout_ends_the_session_and_every_copy_of_it(local_store: LocalStore,
                                                      users_file: Path) -> None:
    app = make_app(local_store, users_file)
    laptop, r = login(app, "lara", "labeler-pass")
    tablet, _ = login(app, "lara", "labeler-pass")
    cookie = laptop.get_cookie("conedata_session").value
    token = r.json["csrf_token"]
    assert whoami(laptop) == "lara" and whoami(tablet) == "lara"
    assert laptop.delete("/api/session", headers={"X-CSRF-Token": token}).status_code == 200
    assert whoami(laptop, cookie) is None  # the old cookie, sent again, is dead
    assert laptop.post("/api/next", headers={"X-CSRF-Token": token}).status_code == 401
    assert whoami(tablet) is None  # logging out ends the user's sessions everywhere
    again, r = login(app, "lara", "labeler-pass")
    assert r.status_code == 200 and whoami(again) == "lara"


def test_the_logout_form_ends_the_session(local_store: LocalStore, users_file: Path) -> None:
    app = make_app(local_store, users_file)
    c, r = login(app, "rita", "reviewer-pass")
    cookie = c.get_cookie("conedata_session").value
    assert c.post("/logout", data={"csrf_token": r.json["csrf_token"]}).status_code == 302
    assert whoami(c, cookie) is None
    assert c.get("/review").status_code == 302


def test_a_logout_in_one_worker_ends_the_session_in_another(local_store: LocalStore,
                                                            users_file: Path) -> None:
    one, two = make_app(local_store, users_file), make_app(local_store, users_file)
    c, r = login(one, "lara", "labeler-pass")
    cookie = c.get_cookie("conedata_session").value
    other = two.test_client()
    assert whoami(other, cookie) == "lara"
    c.delete("/api/session", headers={"X-CSRF-Token": r.json["csrf_token"]})
    assert whoami(other, cookie) is None


def test_a_new_password_or_removal_ends_the_sessions(local_store: LocalStore,
                                                     users_file: Path) -> None:
    app = make_app(local_store, users_file)
    lara, _ = login(app, "lara", "labeler-pass")
    rita, _ = login(app, "rita", "reviewer-pass")
    runner = CliRunner()
    r = runner.invoke(main, ["users", "add", "lara", "--users", str(users_file),
                             "--password", "new-labeler-pass"])
    assert r.exit_code == 0, r.output
    assert whoami(lara) is None and whoami(rita) == "rita"
    assert login(app, "lara", "labeler-pass")[1].status_code == 401
    assert login(app, "lara", "new-labeler-pass")[1].status_code == 200
    r = runner.invoke(main, ["users", "remove", "rita", "--users", str(users_file)])
    assert r.exit_code == 0 and "removed rita" in r.output
    assert whoami(rita) is None
    r = runner.invoke(main, ["users", "remove", "rita", "--users", str(users_file)])
    assert r.exit_code == 2 and "no user 'rita'" in r.output


def test_wrong_passwords_are_throttled_per_name(local_store: LocalStore, users_file: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    now = [1_000_000.0]
    monkeypatch.setattr(throttle.time, "time", lambda: now[0])
    app = make_app(local_store, users_file)
    for _ in range(throttle.NAME_LIMIT):
        assert login(app, "lara", "wrong-pass")[1].status_code == 401
    _, r = login(app, "lara", "labeler-pass")  # even the right one waits now
    assert r.status_code == 429 and r.headers["Retry-After"] == "30"
    assert r.json["message"] == "too many wrong passwords for this name; try again in 30 s"
    # Another worker sees the same count (it is kept beside the users file).
    assert login(make_app(local_store, users_file), "lara", "labeler-pass")[1].status_code == 429
    assert login(app, "rita", "reviewer-pass")[1].status_code == 200  # others are not held up
    now[0] += 31
    assert login(app, "lara", "wrong-pass")[1].status_code == 401
    r = login(app, "lara", "labeler-pass")[1]
    assert r.status_code == 429 and r.headers["Retry-After"] == "60"  # each failure doubles it
    now[0] += 61
    assert login(app, "lara", "labeler-pass")[1].status_code == 200
    for _ in range(throttle.NAME_LIMIT):  # a right password starts the name's count again
        assert login(app, "lara", "wrong-pass")[1].status_code == 401


def test_wrong_passwords_are_throttled_per_address(local_store: LocalStore, users_file: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    now = [2_000_000.0]
    monkeypatch.setattr(throttle.time, "time", lambda: now[0])
    app = make_app(local_store, users_file)
    here = {"REMOTE_ADDR": "10.1.2.3"}
    for i in range(throttle.ADDRESS_LIMIT):
        assert login(app, f"guess{i}", "wrong-pass", **here)[1].status_code == 401
    r = login(app, "rita", "reviewer-pass", **here)[1]
    assert r.status_code == 429 and "for this address" in r.json["message"]
    assert login(app, "rita", "reviewer-pass", REMOTE_ADDR="10.9.9.9")[1].status_code == 200
    now[0] += throttle.FIRST_WAIT + 1
    assert login(app, "rita", "reviewer-pass", **here)[1].status_code == 200


def test_the_login_form_says_why_and_keeps_the_name(local_store: LocalStore, users_file: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(throttle.time, "time", lambda: 3_000_000.0)
    c = make_app(local_store, users_file).test_client()
    token = c.get("/api/session").json["csrf_token"]
    form = {"username": "lara", "password": "wrong-pass", "csrf_token": token}
    for _ in range(throttle.NAME_LIMIT):
        r = c.post("/login", data=form)
        assert r.status_code == 401 and b"Wrong name or password." in r.data
        assert b'value="lara"' in r.data
    r = c.post("/login", data={**form, "password": "labeler-pass"})
    assert r.status_code == 429 and r.headers["Retry-After"] == "30"
    assert b"Too many wrong passwords for this name; try again in 30 s." in r.data


@pytest.mark.parametrize("behind, forwarded, secure", [
    (False, {}, False), (True, {"HTTP_X_FORWARDED_PROTO": "https"}, True)])
def test_cookies_are_secure_behind_a_tls_proxy(tmp_path: Path, users_file: Path,
                                               monkeypatch: pytest.MonkeyPatch, behind: bool,
                                               forwarded: dict[str, str], secure: bool) -> None:
    monkeypatch.setenv("CONEDATA_SECRET_KEY", SECRET)
    config = app_config(store=str(tmp_path / "store"), endpoint_url=None, users=users_file,
                        no_auth=False, host="127.0.0.1", behind_proxy=behind)
    app = create_app({**config, "CLAIM_AHEAD": False, "STATS_AT_EXIT": False})
    c, r = login(app, "lara", "labeler-pass", REMOTE_ADDR="127.0.0.1",
                 HTTP_X_FORWARDED_FOR="203.0.113.9", **forwarded)
    assert r.status_code == 200
    assert ("Secure" in r.headers["Set-Cookie"]) is secure, r.headers["Set-Cookie"]
    seen: list[str] = []
    throttle_ = app.extensions["login_throttle"]
    take = throttle_.take
    monkeypatch.setattr(throttle_, "take",
                        lambda name, address: seen.append(address) or take(name, address))
    login(app, "lara", "wrong-pass", REMOTE_ADDR="127.0.0.1",
          HTTP_X_FORWARDED_FOR="203.0.113.9", **forwarded)
    # Logins are throttled by the client's address, which only a trusted proxy can tell.
    assert seen == ["203.0.113.9" if behind else "127.0.0.1"]


def test_serve_honours_the_secure_cookie_switch(tmp_path: Path, users_file: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CONEDATA_SECRET_KEY", SECRET)
    monkeypatch.setenv("CONEDATA_SECURE_COOKIES", "1")
    config = app_config(store=str(tmp_path / "store"), endpoint_url=None, users=users_file,
                        no_auth=False, host="127.0.0.1")
    _, r = login(create_app({**config, "CLAIM_AHEAD": False, "STATS_AT_EXIT": False}), "lara", "labeler-pass")
    assert "Secure" in r.headers["Set-Cookie"]


def test_a_login_lands_each_role_on_its_page(local_store: LocalStore, users_file: Path) -> None:
    """A reviewer or an admin lands on the review page, a labeler on the label page, from the
    login form without `next`, from `/`, and as the JSON login's `home` (issue 27 item 9)."""
    add_user(users_file, "adam", "admin-pass", "admin")
    app = make_app(local_store, users_file)
    anon = app.test_client()
    assert anon.get("/").headers["Location"] == "/login"  # not /login?next=/label
    for name, password, home in (("rita", "reviewer-pass", "/review"),
                                 ("adam", "admin-pass", "/review"),
                                 ("lara", "labeler-pass", "/label")):
        c = app.test_client()
        token = c.get("/api/session").json["csrf_token"]
        r = c.post("/login", data={"username": name, "password": password, "csrf_token": token})
        assert r.status_code == 302 and r.headers["Location"] == home, (name, r.headers)
        assert c.get("/").headers["Location"] == home
        assert c.get("/api/session").json["home"] == home
        token = c.get("/api/session").json["csrf_token"]
        r = c.post("/login?next=/progress", data={"username": name, "password": password,
                                                  "csrf_token": token})
        assert r.headers["Location"] == "/progress"  # where she asked to go, whoever she is
    assert not list(local_store.list("claims/"))  # no page claimed a crop on the way
    free = make_app(local_store, users_file, NO_AUTH=True).test_client()
    assert free.get("/").headers["Location"] == "/label"  # no-auth: the label page asks the name
    for page, back in (("/review", "/review"), ("/progress", "/progress"), ("/label", "/label")):
        token = free.get("/api/session").json["csrf_token"]
        r = free.post("/logout", data={"csrf_token": token}, headers={"Referer": f"http://x{page}"})
        assert r.headers["Location"] == back  # Change name: asked again where she was
