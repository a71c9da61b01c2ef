"""The HTML pages: label, review, progress, login."""

from __future__ import annotations

import re
from collections.abc import Callable
from functools import wraps
from typing import Any
from urllib.parse import urlparse

from flask import (
    Blueprint,
    current_app,
    flash,
    make_response,
    redirect,
    render_template,
    request,
    url_for,
)

from conedata.roles import REVIEWER_ROLES

from . import auth
from .throttle import Throttled

bp = Blueprint("pages", __name__)


def page_login_required(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Pages redirect to the login page; with --no-auth the page asks for a name itself."""

    @wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        if not current_app.config["NO_AUTH"] and auth.current_user()[0] is None:
            return redirect(url_for("pages.login", next=request.full_path.rstrip("?")))
        return fn(*args, **kwargs)

    return wrapper


def home(role: str | None) -> str:
    """Where a person lands: a reviewer or an admin on the review page, a labeler (and the
    no-auth name, which the label page asks for) on the label page. Neither claims a crop by
    being opened from here: the review page claims none, the label page is the ask."""
    if role in REVIEWER_ROLES and not current_app.config["NO_AUTH"]:
        return url_for("pages.review")
    return url_for("pages.label")


@bp.get("/")
def index() -> Any:
    name, role = auth.current_user()
    if name is None and not current_app.config["NO_AUTH"]:
        return redirect(url_for("pages.login"))  # no `next`: the login lands by role
    return redirect(home(role))


@bp.get("/label")
@page_login_required
def label() -> Any:
    return render_template("label.html", page="label")


@bp.get("/review")
@page_login_required
def review() -> Any:
    return render_template("review.html", page="review")


@bp.get("/progress")
@page_login_required
def progress() -> Any:
    return render_template("progress.html", page="progress")


# A path on this site: no scheme or host ("//x", "/\\x" are hosts to a browser), no control
# characters (CR/LF would split the Location header), nothing but printable ASCII.
_SAFE_PATH = re.compile(r"/(?![/\\])[\x21-\x7e]*")


def _safe_next(target: str | None, role: str) -> str:
    """Where to go after logging in: `target` if it is a path on this site, else the role's
    home page."""
    if not target or not _SAFE_PATH.fullmatch(target) or "\\" in target \
            or urlparse(target).netloc:
        return home(role)
    return target


@bp.route("/login", methods=["GET", "POST"])
def login() -> Any:
    if current_app.config["NO_AUTH"]:
        return redirect(url_for("pages.label"))
    if request.method == "POST":
        name = request.form.get("username", "")
        try:
            role = auth.check_login(name, request.form.get("password", ""))
        except (auth.LoginRefused, Throttled) as e:
            flash(str(e)[:1].upper() + str(e)[1:] + ".")
            status = 429 if isinstance(e, Throttled) else 401
            resp = make_response(render_template("login.html", page="login", username=name),
                                 status)
            if isinstance(e, Throttled):
                resp.headers["Retry-After"] = str(e.seconds)
            return resp
        auth.log_in(name, role)
        return redirect(_safe_next(request.args.get("next"), role))
    return render_template("login.html", page="login", username="")


@bp.post("/logout")
def logout() -> Any:
    auth.log_out()
    if not current_app.config["NO_AUTH"]:
        return redirect(url_for("pages.login"))
    # No logins: the page it came from asks for the new name (the label page would claim).
    back = urlparse(request.referrer or "").path
    stay = back in (url_for("pages.review"), url_for("pages.progress"))
    return redirect(back if stay else url_for("pages.label"))


@bp.after_app_request
def _security_headers(resp: Any) -> Any:
    resp.headers.setdefault("X-Content-Type-Options", "nosniff")
    resp.headers.setdefault("X-Frame-Options", "DENY")
    resp.headers.setdefault("Referrer-Policy", "same-origin")
    if resp.mimetype == "text/html":
        resp.headers.setdefault(
            "Content-Security-Policy",
            "default-src 'self'; img-src 'self' data: blob:; style-src 'self'; "
            "script-src 'self'; frame-ancestors 'none'",
        )
    return resp
