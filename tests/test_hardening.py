"""What an attacker tried (issue 16): bad bodies, header injection, long names, server paths."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from app import create_app
from app.bodies import BadBody, parse_json
from cli import main
from conedata import synth
from conedata.bounded_json import MAX_JSON_DEPTH as MAX_DEPTH
from conedata.layout import image_key
from conedata.schema import SchemaError, parse_annotation
from conedata.storage import LocalStore

SECRET = "hardening-secret-0123456789abcdef"


@pytest.fixture
def crop(local_store: LocalStore) -> synth.SynthCrop:
    c = next(iter(synth.generate(1, seed=3)))
    local_store.put(image_key(c.name), c.data)
    return c


def client(store: Any) -> tuple[Any, dict[str, str]]:
    """A no-auth client with a labeler name and the headers a save sends."""
    app = create_app({"STORE": store, "NO_AUTH": True, "SECRET_KEY": SECRET})
    c = app.test_client()
    token = c.get("/api/session").json["csrf_token"]
    token = c.post("/api/session", json={"labeler": "mallory"},
                   headers={"X-CSRF-Token": token}).json["csrf_token"]
    return c, {"X-CSRF-Token": token, "Content-Type": "application/json", "If-None-Match": "*"}


def _points(value: str) -> str:
    pairs = ",".join(f"[{value},1]" for _ in range(6))
    return '{"status":"labeled","keypoints":[' + pairs + '],"visibility":[2,2,2,2,2,2]}'


DEEP = "[" * 30_000 + "]" * 30_000  # 60 KB: under the 64 KiB cap, far past the recursion limit
NESTED = '{"status":' + "[" * 50 + "]" * 50 + "}"  # deep enough to refuse, not to recurse out
BIG_INT = _points("1" * 400)


@pytest.mark.parametrize("method, route", [
    ("put", "/api/annotations/{image}"), ("post", "/api/geometry"), ("post", "/api/next"),
    ("post", "/api/session")])
@pytest.mark.parametrize("body, needle", [
    (DEEP, "nested more than"), (NESTED, "nested more than"), (BIG_INT, "more than 18 digits"),
    ("{", "not valid JSON")], ids=["deep", "nested", "big-int", "broken"])
def test_bad_bodies_are_400_with_the_reason(local_store: LocalStore, crop: synth.SynthCrop,
                                            method: str, route: str, body: str,
                                            needle: str) -> None:
    c, headers = client(local_store)
    r = getattr(c, method)(route.format(image=image_key(crop.name)), data=body, headers=headers)
    assert r.status_code == 400, r.data[:300]
    assert needle in r.json["message"]


def test_the_parser_takes_what_the_api_needs() -> None:
    assert parse_json(_points("12.5").encode())["keypoints"][0] == [12.5, 1]
    assert parse_json(b'{"a": -123456789012345678}') == {"a": -123456789012345678}
    ok = "[" * MAX_DEPTH + "]" * MAX_DEPTH
    assert parse_json(ok.encode()) is not None
    with pytest.raises(BadBody, match="nested"):
        parse_json(("[" + ok + "]").encode())


def test_a_huge_integer_in_a_file_is_a_schema_error_not_a_crash() -> None:
    # A stored file is read by the schema without the API's parser in front of it.
    ann = {"schema_version": 1, "status": "labeled", "visibility": [2] * 6,
           "keypoints": [[10 ** 400, 1]] + [[1, 1]] * 5}
    with pytest.raises(SchemaError, match="too large for a float"):
        parse_annotation(ann)


@pytest.mark.parametrize("target", ["%2F%0D%0AX", "%2F%0AX", "/%0d%0aSet-Cookie:x=1", "%2F%09x",
                                    "/%5C%5Cevil.example", "%5C%5Cevil.example", "//evil.example",
                                    "https://evil.example/", "/label%00"])
def test_next_with_control_characters_or_hosts_goes_to_the_queue(tmp_path: Path,
                                                                 local_store: LocalStore,
                                                                 target: str) -> None:
    from app.auth import add_user

    users = tmp_path / "users.json"
    add_user(users, "rita", "reviewer-pass", "reviewer")
    c = create_app({"STORE": local_store, "USERS_FILE": str(users), "SECRET_KEY": SECRET})
    c = c.test_client()
    token = c.get("/api/session").json["csrf_token"]
    r = c.post(f"/login?next={target}", data={"username": "rita", "password": "reviewer-pass",
                                              "csrf_token": token})
    # rita reviews: without a usable `next` she lands on the review page (issue 27 item 9)
    assert r.status_code == 302 and r.headers["Location"] == "/review", r.headers.get("Location")


def test_a_safe_next_is_followed(tmp_path: Path, local_store: LocalStore) -> None:
    from app.auth import add_user

    users = tmp_path / "users.json"
    add_user(users, "rita", "reviewer-pass", "reviewer")
    c = create_app({"STORE": local_store, "USERS_FILE": str(users),
                    "SECRET_KEY": SECRET}).test_client()
    token = c.get("/api/session").json["csrf_token"]
    r = c.post("/login?next=%2Freview%3Fstatus%3Dlabeled", data={
        "username": "rita", "password": "reviewer-pass", "csrf_token": token})
    assert r.status_code == 302 and r.headers["Location"] == "/review?status=labeled"


LONG = "a" * 300 + ".jpg"
EDGE = "b" * 251 + ".jpg"  # fits as a crop (255 bytes), not as annotations/<name>.json


@pytest.mark.parametrize("method, route", [
    ("get", "/api/images/cone_img/{n}"), ("get", "/api/annotations/cone_img/{n}"),
    ("put", "/api/annotations/cone_img/{n}"), ("put", "/api/claims/cone_img/{n}"),
    ("delete", "/api/claims/cone_img/{n}"), ("get", "/api/images/{n}")])
@pytest.mark.parametrize("name", [LONG, EDGE, "é" * 130 + ".jpg"], ids=["300", "251", "utf8"])
def test_a_name_too_long_for_a_file_is_400(local_store: LocalStore, crop: synth.SynthCrop,
                                           method: str, route: str, name: str) -> None:
    c, headers = client(local_store)
    r = getattr(c, method)(route.format(n=name), data="{}", headers=headers)
    assert r.status_code == 400 and "longer than 255 bytes" in r.json["message"], r.data[:300]
    assert str(local_store.root) not in r.get_data(as_text=True)


def test_no_answer_carries_a_server_path(local_store: LocalStore, crop: synth.SynthCrop) -> None:
    c, headers = client(local_store)
    image = image_key(crop.name)
    root = str(local_store.root)
    # The store breaks under the server: its folders become files, which the OS refuses with
    # messages that name the full path.
    shutil.rmtree(local_store.root / "cone_img")
    (local_store.root / "cone_img").write_text("not a folder")
    (local_store.root / "claims").mkdir(exist_ok=True)
    (local_store.root / "claims" / f"{crop.name}.json").mkdir()
    (local_store.root / "annotations").write_text("not a folder")
    answers = [
        c.get(f"/api/images/{image}"), c.get(f"/api/annotations/{image}"),
        c.put(f"/api/annotations/{image}", json={"status": "rejected", "reject_reason": "blurry"},
              headers=headers),
        c.post("/api/next", headers=headers), c.put(f"/api/claims/{image}", headers=headers),
        c.delete(f"/api/claims/{image}", headers=headers), c.get("/api/annotations"),
        c.get("/api/progress"), c.get(f"/api/images/cone_img/{LONG}"),
        c.get("/api/images/cone_img/..%2F..%2Fetc%2Fpasswd"), c.get("/label"), c.get("/nope"),
    ]
    statuses = [r.status_code for r in answers]
    assert any(s >= 500 for s in statuses), statuses  # the store really was broken
    for r in answers:
        text = r.get_data(as_text=True)
        assert root not in text and "/tmp/" not in text and "Errno" not in text, (r.status, text)


@pytest.mark.parametrize("key", ["short", "aaaaaaaaaaaaaaaaaaaaaaaa", "abababababababababababab"])
def test_a_weak_secret_key_is_one_line(tmp_path: Path, key: str) -> None:
    r = CliRunner().invoke(main, ["serve", "--no-auth", "--store", str(tmp_path)],
                           env={"CONEDATA_SECRET_KEY": key})
    assert r.exit_code == 2 and "Traceback" not in r.output, r.output
    assert "CONEDATA_SECRET_KEY is too weak" in r.output
    assert len(r.output.strip().splitlines()) == 1


def test_users_list_on_a_missing_file(tmp_path: Path) -> None:
    r = CliRunner().invoke(main, ["users", "list", "--users", str(tmp_path / "nope.json")])
    assert r.exit_code == 2 and "does not exist" in r.output and "Traceback" not in r.output
