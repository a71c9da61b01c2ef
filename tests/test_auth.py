"""Users, logins, roles, CSRF, the secret key and the --no-auth guard."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from app import create_app
from app.auth import add_user, ensure_secret_file, is_loopback, read_users
from app.errors import ConfigError
from app.serve import ServeError, app_config
from cli import main
from conedata import synth
from conedata.layout import annotation_key, image_key
from conedata.schema import parse_annotation
from conedata.storage import LocalStore


@pytest.fixture
def users_file(tmp_path: Path) -> Path:
    path = tmp_path / "users.json"
    add_user(path, "lara", "labeler-pass", "labeler")
    add_user(path, "lena", "labeler-pass", "labeler")
    add_user(path, "rita", "reviewer-pass", "reviewer")
    return path


@pytest.fixture
def crops(local_store: LocalStore) -> list[synth.SynthCrop]:
    out = list(synth.generate(3, seed=5))
    for c in out:
        local_store.put(image_key(c.name), c.data)
    return out


@pytest.fixture
def app(local_store: LocalStore, users_file: Path, crops: Any) -> Any:
    return create_app({"TESTING": True, "STORE": local_store, "USERS_FILE": str(users_file)})


def login(app: Any, name: str, password: str) -> tuple[Any, str]:
    c = app.test_client()
    token = c.get("/api/session").json["csrf_token"]
    r = c.post("/api/session", json={"labeler": name, "password": password},
               headers={"X-CSRF-Token": token})
    return c, (r.json or {}).get("csrf_token", token) if r.status_code == 200 else r.status_code


@pytest.mark.parametrize("text", ['["lara"]', '{"users": ["lara"]}', '{"users": {"lara": ', "\x00"])
def test_adding_to_a_file_that_is_not_a_users_file_changes_nothing(tmp_path, text) -> None:
    path = tmp_path / "users.json"
    path.write_text(text)
    with pytest.raises(ValueError, match="not a users file"):
        add_user(path, "nina", "a-long-pass", "labeler")
    assert path.read_text() == text
    res = CliRunner().invoke(main, ["users", "add", "nina", "--users", str(path),
                                    "--password", "a-long-pass"])
    assert res.exit_code == 2 and "not a users file" in res.output and "Traceback" not in res.output
    assert path.read_text() == text


def test_an_empty_users_file_is_one_without_users(tmp_path) -> None:
    path = tmp_path / "users.json"
    path.write_text("\n")
    assert read_users(path) == {} and add_user(path, "nina", "a-long-pass", "labeler")
    assert set(read_users(path)) == {"nina"}


def test_adding_a_user_keeps_entries_it_cannot_read(users_file: Path) -> None:
    data = json.loads(users_file.read_text())
    data["users"]["old"] = {"role": "superuser", "password_hash": "x"}  # a newer version's role?
    users_file.write_text(json.dumps(data))
    add_user(users_file, "nina", "a-long-pass", "labeler")
    kept = json.loads(users_file.read_text())["users"]
    assert kept["old"] == {"role": "superuser", "password_hash": "x"}
    assert set(read_users(users_file)) == {"lara", "lena", "rita", "nina"}


def test_a_half_edited_users_file_keeps_the_users_the_app_had(app, users_file: Path) -> None:
    assert login(app, "rita", "reviewer-pass")[1] != 401
    text = users_file.read_text()
    users_file.write_text(text[: len(text) // 2])  # saved mid-edit
    os.utime(users_file, (1, 1))  # a new mtime even on a coarse clock
    c, token = login(app, "rita", "reviewer-pass")
    assert isinstance(token, str)  # logged in: not a 500, not everyone locked out
    users_file.write_text(text)
    assert isinstance(login(app, "lara", "labeler-pass")[1], str)


def test_the_session_signer_follows_the_secret_key(app) -> None:
    c, token = login(app, "rita", "reviewer-pass")
    assert c.get("/api/session").json["labeler"] == "rita"
    old, cookie = app.secret_key, c.get_cookie("conedata_session").value
    app.secret_key = "a-new-key-" + "x" * 40  # rotated: the signer made for the old key is stale
    assert c.get("/api/session").json["labeler"] is None
    c.set_cookie("conedata_session", cookie)
    app.config["SECRET_KEY_FALLBACKS"] = [old]
    assert c.get("/api/session").json["labeler"] == "rita"


def test_users_file_holds_hashes_only(users_file: Path) -> None:
    text = users_file.read_text()
    assert "labeler-pass" not in text
    users = read_users(users_file)
    assert users["rita"]["role"] == "reviewer"
    assert users["lara"]["password_hash"].startswith(("scrypt:", "pbkdf2:"))
    assert stat.S_IMODE(users_file.stat().st_mode) == 0o600


@pytest.mark.parametrize("name, password, role, needle", [
    ("bad/name", "longenough", "labeler", "invalid user name"),
    ("ok", "short", "labeler", "at least 8"),
    ("ok", "longenough", "boss", "role must be"),
], ids=["name", "password", "role"])
def test_add_user_refuses(tmp_path: Path, name: str, password: str, role: str, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        add_user(tmp_path / "u.json", name, password, role)


def test_cli_users_add_and_list(tmp_path: Path) -> None:
    path = tmp_path / "users.json"
    runner = CliRunner()
    r = runner.invoke(main, ["users", "add", "masha", "--role", "reviewer", "--users", str(path)],
                      input="s3cret-pass\ns3cret-pass\n")
    assert r.exit_code == 0, r.output
    assert "added masha (reviewer)" in r.output
    r = runner.invoke(main, ["users", "list", "--users", str(path)])
    assert r.exit_code == 0 and "masha\treviewer" in r.output
    r = runner.invoke(main, ["users", "add", "x", "--users", str(path)], input="short\nshort\n")
    assert r.exit_code == 2 and "at least 8" in r.output and "Traceback" not in r.output


def test_login_roles_and_logout(app: Any) -> None:
    c, status = login(app, "lara", "wrong-pass")
    assert status == 401
    c, status = login(app, "nobody", "whatever-pass")
    assert status == 401
    c, token = login(app, "lara", "labeler-pass")
    s = c.get("/api/session").json
    assert (s["labeler"], s["role"], s["auth"]) == ("lara", "labeler", True)
    assert c.delete("/api/session", headers={"X-CSRF-Token": token}).status_code == 200
    assert c.get("/api/session").json["labeler"] is None
    assert c.post("/api/next", headers={"X-CSRF-Token": token}).status_code in (401, 403)


def test_pages_redirect_to_login_and_form_login(app: Any) -> None:
    c = app.test_client()
    r = c.get("/review")
    assert r.status_code == 302 and "/login?next=/review" in r.headers["Location"]
    page = c.get("/login")
    assert page.status_code == 200
    token = c.get("/api/session").json["csrf_token"]
    r = c.post("/login?next=/review", data={"username": "rita", "password": "reviewer-pass"})
    assert r.status_code == 403  # no CSRF token in the form
    r = c.post("/login?next=/review", data={"username": "rita", "password": "nope-nope",
                                            "csrf_token": token})
    assert r.status_code == 401 and b"Wrong name or password" in r.data
    r = c.post("/login?next=//evil.example/x", data={"username": "rita",
                                                      "password": "reviewer-pass",
                                                      "csrf_token": token})
    assert r.status_code == 302 and r.headers["Location"] == "/review"  # no open redirect: her home
    assert c.get("/review").status_code == 200


def test_labeler_cannot_edit_others_reviewer_can(app: Any, local_store: LocalStore,
                                                 crops: list[synth.SynthCrop]) -> None:
    crop = crops[0]
    image = image_key(crop.name)
    ann = {"schema_version": 1, "status": "labeled", "keypoints": crop.keypoints,
           "visibility": crop.visibility, "labeler": "lena", "image": image}
    etag = local_store.put(annotation_key(crop.name), parse_annotation(ann).to_json())
    body = {"status": "rejected", "reject_reason": "blurry"}
    c, token = login(app, "lara", "labeler-pass")
    r = c.put(f"/api/annotations/{image}", json=body,
              headers={"X-CSRF-Token": token, "If-Match": f'"{etag}"'})
    assert r.status_code == 403 and "only reviewers" in r.json["message"]
    c, token = login(app, "rita", "reviewer-pass")
    r = c.put(f"/api/annotations/{image}", json=body,
              headers={"X-CSRF-Token": token, "If-Match": f'"{etag}"'})
    # The reviewer's edit stays lena's work, recorded as edited by rita (issue 19).
    assert r.status_code == 200 and r.json["annotation"]["labeler"] == "lena"
    assert r.json["annotation"]["edited_by"] == "rita"


def test_claims_of_others_block_even_reviewers(app: Any, crops: list[synth.SynthCrop]) -> None:
    lara, lt = login(app, "lara", "labeler-pass")
    image = lara.post("/api/next", headers={"X-CSRF-Token": lt}).json["image"]
    rita, rt = login(app, "rita", "reviewer-pass")
    r = rita.put(f"/api/annotations/{image}", json={"status": "rejected", "reject_reason": "other"},
                 headers={"X-CSRF-Token": rt, "If-None-Match": "*"})
    assert r.status_code == 409
    r = rita.delete(f"/api/claims/{image}", headers={"X-CSRF-Token": rt})
    assert r.status_code == 409  # only admins release someone else's live claim


def test_user_removed_from_file_loses_access(app: Any, users_file: Path) -> None:
    c, token = login(app, "lena", "labeler-pass")
    assert c.post("/api/next", headers={"X-CSRF-Token": token}).status_code == 200
    data = json.loads(users_file.read_text())
    del data["users"]["lena"]
    users_file.write_text(json.dumps(data))
    os.utime(users_file, (1, 1))  # a new mtime, however fast the test runs
    assert c.post("/api/next", headers={"X-CSRF-Token": token}).status_code == 401


def test_secret_key_file_is_made_once_with_0600(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                local_store: LocalStore, users_file: Path) -> None:
    monkeypatch.delenv("CONEDATA_SECRET_KEY", raising=False)
    key_file = tmp_path / "secret"
    a = create_app({"STORE": local_store, "USERS_FILE": str(users_file),
                    "SECRET_FILE": str(key_file)})
    b = create_app({"STORE": local_store, "USERS_FILE": str(users_file),
                    "SECRET_FILE": str(key_file)})
    assert a.secret_key == b.secret_key and len(a.secret_key) >= 32
    assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
    # Beside the users file when no file is named.
    c = create_app({"STORE": local_store, "USERS_FILE": str(users_file)})
    assert Path(str(users_file) + ".secret").exists() and c.secret_key != a.secret_key
    key_file.chmod(0o644)
    with pytest.raises(ConfigError, match="readable by others"):
        ensure_secret_file(key_file)
    monkeypatch.setenv("CONEDATA_SECRET_KEY", "short")
    with pytest.raises(ConfigError, match="at least 16"):
        create_app({"STORE": local_store, "NO_AUTH": True})


def test_no_placeholder_secret_anywhere() -> None:
    root = Path(__file__).resolve().parent.parent / "app"
    for path in root.rglob("*.py"):
        text = path.read_text()
        assert "SECRET_KEY=\"dev\"" not in text and "'dev'" not in text, path


def test_app_needs_users_or_no_auth(local_store: LocalStore) -> None:
    with pytest.raises(ConfigError, match="no users file"):
        create_app({"STORE": local_store, "SECRET_KEY": "x" * 32})


def test_create_app_from_environment(monkeypatch: pytest.MonkeyPatch, local_store: LocalStore,
                                     users_file: Path) -> None:
    monkeypatch.setenv("CONEDATA_STORE", str(local_store.root))
    monkeypatch.setenv("CONEDATA_USERS", str(users_file))
    monkeypatch.setenv("CONEDATA_SECRET_KEY", "env-secret-0123456789abcdef")
    monkeypatch.setenv("CONEDATA_CLAIM_TTL", "42")
    app = create_app()
    assert app.extensions["store"].url == local_store.url
    assert app.config["USERS_FILE"] == str(users_file) and not app.config["NO_AUTH"]
    assert app.extensions["claims"].ttl == 42
    assert app.secret_key == "env-secret-0123456789abcdef"


@pytest.mark.parametrize("host, ok", [("127.0.0.1", True), ("::1", True), ("localhost", True),
                                      ("127.5.5.5", True), ("0.0.0.0", False), ("::", False),
                                      ("192.168.1.10", False), ("example.invalid", False)])
def test_loopback(host: str, ok: bool) -> None:
    assert is_loopback(host) is ok


def test_serve_refuses_unsafe_options(tmp_path: Path, users_file: Path,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CONEDATA_SECRET_KEY", "serve-secret-0123456789abcdef")
    kw: dict[str, Any] = {"store": str(tmp_path), "endpoint_url": None}
    with pytest.raises(ServeError, match="loopback"):
        app_config(**kw, users=None, no_auth=True, host="0.0.0.0")
    with pytest.raises(ServeError, match="--users FILE"):
        app_config(**kw, users=None, no_auth=False, host="127.0.0.1")
    with pytest.raises(ServeError, match="does not exist"):
        app_config(**kw, users=tmp_path / "nope.json", no_auth=False, host="0.0.0.0")
    with pytest.raises(ServeError, match="not both"):
        app_config(**kw, users=users_file, no_auth=True, host="127.0.0.1")
    cfg = app_config(**kw, users=users_file, no_auth=False, host="0.0.0.0")
    assert cfg["USERS_FILE"] == str(users_file) and cfg["SECRET_KEY"]
    r = CliRunner().invoke(main, ["serve", "--no-auth", "--host", "0.0.0.0", "--store",
                                  str(tmp_path)])
    assert r.exit_code == 2 and "loopback" in r.output


def test_user_text_is_escaped(app: Any) -> None:
    r = app.test_client().get("/nope/<script>alert(1)</script>")
    assert r.status_code == 404 and b"<script>alert(1)" not in r.data
    page = app.test_client().get("/login")
    assert "Content-Security-Policy" in page.headers
    assert "script-src 'self'" in page.headers["Content-Security-Policy"]
