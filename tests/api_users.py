"""An app with a users file, and a test client logged in as one of its users (roles from the file),
for the API tests of review and returned crops."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from app import create_app
from app.auth import add_user

SECRET = "test-secret-key-0123456789abcdef"
TEAM = {"lara": "labeler", "lena": "labeler", "rita": "reviewer"}


def team_app(store: Any, tmp_path: Path, **config: Any) -> Any:
    """An app on `store` whose users are TEAM, each with the password `<name>-password`."""
    users = tmp_path / "users.json"
    if not users.exists():
        for name, role in TEAM.items():
            add_user(users, name, f"{name}-password", role)
    return create_app({"TESTING": True, "STORE": store, "USERS_FILE": str(users),
                       "SECRET_KEY": SECRET, **config})


class User:
    """A test client logged in with a password."""

    def __init__(self, app: Any, name: str) -> None:
        self.name = name
        self.c = app.test_client()
        token = self.c.get("/api/session").json["csrf_token"]
        r = self.c.post("/api/session", json={"labeler": name, "password": f"{name}-password"},
                        headers={"X-CSRF-Token": token})
        assert r.status_code == 200, r.json
        self.token = r.json["csrf_token"]

    def h(self, **more: str) -> dict[str, str]:
        return {"X-CSRF-Token": self.token, **more}

    def get(self, image: str) -> Any:
        return self.c.get(f"/api/annotations/{image}")

    def review(self, image: str, body: Any, etag: str | None) -> Any:
        headers = self.h(**({"If-Match": etag} if etag else {}))
        return self.c.post(f"/api/reviews/{image}", data=json.dumps(body),
                           content_type="application/json", headers=headers)

    def put(self, image: str, body: dict[str, Any], **headers: str) -> Any:
        return self.c.put(f"/api/annotations/{image}", data=json.dumps(body),
                          content_type="application/json", headers=self.h(**headers))

    def next(self, exclude: list[str] | None = None) -> Any:
        return self.c.post("/api/next", json={"exclude": exclude or []}, headers=self.h())
