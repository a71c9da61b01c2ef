"""Who is logged in: GET, POST and DELETE /api/session."""

from __future__ import annotations

from typing import Any

from flask import Blueprint, abort, current_app, jsonify

from .. import auth
from ..bodies import json_body
from ..pages import home

bp = Blueprint("session", __name__)


def _session_body() -> dict[str, Any]:
    name, role = auth.current_user()
    return {"labeler": name, "role": role, "csrf_token": auth.csrf_token(),
            "auth": not current_app.config["NO_AUTH"],
            "home": home(role) if name else None}  # the page a login lands on


@bp.get("/session")
def get_session() -> Any:
    return jsonify(_session_body())


@bp.post("/session")
def post_session() -> Any:
    """No-auth: `{"labeler": NAME}` sets the name. Otherwise `{"labeler", "password"}` logs in."""
    body = json_body()
    if not isinstance(body, dict):
        abort(400, "send a JSON object")
    name = body.get("labeler")
    if not isinstance(name, str) or not auth.valid_name(name):
        abort(400, "labeler must be 1-40 letters, digits, '_', '.', '-' or spaces")
    if current_app.config["NO_AUTH"]:
        auth.log_in(name, "reviewer")
    else:
        try:
            role = auth.check_login(name, body.get("password"))
        except auth.LoginRefused as e:
            abort(401, str(e))
        auth.log_in(name, role)  # Throttled: 429 (errors.py)
    return jsonify(_session_body())


@bp.delete("/session")
def delete_session() -> Any:
    auth.log_out()
    return jsonify(_session_body())
