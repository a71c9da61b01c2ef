"""Users, sessions, CSRF and the secret key."""

from __future__ import annotations

import contextlib
import fcntl
import hmac
import ipaddress
import json
import logging
import os
import re
import secrets
import socket
import stat
import tempfile
from collections.abc import Callable, Iterator
from functools import wraps
from pathlib import Path
from typing import Any

from flask import Flask, abort, current_app, request, session
from werkzeug.security import check_password_hash, generate_password_hash

from conedata.roles import ROLES

from .errors import ConfigError
from .throttle import LoginThrottle

NAME_RE = re.compile(r"^[\w][\w.\- ]{0,39}$")
SAFE_METHODS = {"GET", "HEAD", "OPTIONS"}

log = logging.getLogger("conedata.app")


def valid_name(name: Any) -> bool:
    """A labeler name: 1-40 word characters, dots, dashes or spaces, starting with a word one."""
    return isinstance(name, str) and bool(NAME_RE.match(name)) and name == name.strip()


# --- the secret key ---------------------------------------------------------------------------


def secret_key(app: Flask) -> str:
    """The secret key for `app` (see `secret_key_for`)."""
    return secret_key_for(app.config, app.instance_path)


def secret_key_for(config: Any, instance_path: str) -> str:
    """CONEDATA_SECRET_KEY, else a key generated once and kept in a 0600 file.

    The file is SECRET_FILE, else `<users file>.secret`, else `secret_key` in the instance
    folder. Several workers may start at once: the first link wins and all read the same key.
    """
    env = os.environ.get("CONEDATA_SECRET_KEY")
    if env:
        if len(env) < 16 or len(set(env)) < 8:
            raise ConfigError("CONEDATA_SECRET_KEY is too weak: use at least 16 characters, 8 "
                              "of them different (e.g. `openssl rand -hex 32`)")
        return env
    if config.get("SECRET_FILE"):
        path = Path(config["SECRET_FILE"])
    elif config.get("USERS_FILE"):
        path = Path(str(config["USERS_FILE"]) + ".secret")
    else:
        path = Path(instance_path) / "secret_key"
    return ensure_secret_file(path)


def ensure_secret_file(path: Path) -> str:
    """Read the key in `path`, creating it (mode 0600, atomically) if it does not exist."""
    try:
        return _secret_file(path)
    except OSError as e:
        raise ConfigError(f"cannot read or make the secret key file {path}: {e.strerror}; "
                          "set CONEDATA_SECRET_KEY or a writable CONEDATA_SECRET_FILE") from None


def _secret_file(path: Path) -> str:
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".secret-")
        try:
            os.fchmod(fd, 0o600)
            os.write(fd, secrets.token_hex(32).encode())
            os.close(fd)
            # Fails if another worker got there first: then everyone uses theirs.
            with contextlib.suppress(FileExistsError):
                os.link(tmp, path)
        finally:
            os.unlink(tmp)
    mode = path.stat().st_mode & 0o777
    if mode & 0o077:
        raise ConfigError(f"secret key file {path} is readable by others (mode {mode:o}); chmod 600")
    key = path.read_text().strip()
    if len(key) < 32:
        raise ConfigError(f"secret key file {path} holds a key shorter than 32 characters")
    return key


# --- users -------------------------------------------------------------------------------------


class Users:
    """The users file: JSON `{"users": {name: {"role", "password_hash", "generation",
    "epoch"}}}`, re-read on change. A user's sessions carry their generation and epoch; raising
    the generation (logout, a new password) ends every session made before, and the epoch, drawn
    at random when the name is added, ends them for good when the name is removed: a name added
    again gets a new one, so no cookie made before the removal works again."""

    def __init__(self, path: str | os.PathLike[str] | None) -> None:
        self.path = Path(path) if path else None
        self._mtime: float | None = None
        self._users: dict[str, dict[str, Any]] = {}

    def _load(self) -> dict[str, dict[str, Any]]:
        if self.path is None:
            return {}
        try:
            mtime = self.path.stat().st_mtime_ns
        except FileNotFoundError:
            return {}
        if mtime != self._mtime:
            try:
                self._users = read_users(self.path)
            except ValueError as e:  # half-edited, say: keep the users we had, look again later
                log.warning("%s", e)
                return self._users
            self._mtime = mtime
        return self._users

    def check(self, name: str, password: str) -> str | None:
        """The user's role if the password is right, else None."""
        user = self._load().get(name)
        if user is None:
            # Same work either way, so timing does not tell which names exist.
            check_password_hash(_DUMMY_HASH, password)
            return None
        if check_password_hash(user["password_hash"], password):
            return str(user["role"])
        return None

    def standing(self, name: str) -> tuple[str, int, str | None] | None:
        """(role, session generation, epoch) of `name`, None if there is no such user. The
        epoch is the random value drawn when the name was added (None in files from before
        epochs)."""
        user = self._load().get(name)
        return (str(user["role"]), _generation(user), _epoch(user)) if user else None

    def end_sessions(self, name: str) -> None:
        """End every session of `name` (on every device), by raising their generation."""
        if self.path is not None:
            end_sessions(self.path, name)
            self._mtime = None  # read it again even on a coarse clock


def _generation(user: dict[str, Any]) -> int:
    gen = user.get("generation", 0)
    return gen if isinstance(gen, int) and not isinstance(gen, bool) else 0


def _epoch(user: dict[str, Any]) -> str | None:
    epoch = user.get("epoch")
    return epoch if isinstance(epoch, str) else None


_DUMMY_HASH = generate_password_hash("not a password")


def _users_in(path: Path) -> dict[str, Any]:
    """Every entry of a users file as written, {} if it does not exist; ValueError if it is
    not one (so that nothing rewrites it without entries it could not read)."""
    text = path.read_text() if path.exists() else ""
    if not text.strip():  # none yet (an empty file holds nothing to lose)
        return {}
    try:
        data = json.loads(text)
    except ValueError as e:
        raise ValueError(f"{path} is not a users file (not JSON: {e}); left as it is") from None
    if not isinstance(data, dict) or not isinstance(data.get("users", {}), dict):
        raise ValueError(f'{path} is not a users file (not {{"users": {{...}}}}); left as it is')
    return dict(data.get("users", {}))


def read_users(path: Path) -> dict[str, dict[str, Any]]:
    """The valid users in a users file, {} if it does not exist."""
    return {k: v for k, v in _users_in(path).items()
            if isinstance(v, dict) and v.get("role") in ROLES}


@contextlib.contextmanager
def _editing(path: Path) -> Iterator[dict[str, Any]]:
    """The users file's entries to change in place, written back atomically when the block
    ends; one writer at a time (the CLI and every worker of every server)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(f"{path}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        users = _users_in(path)  # entries this version cannot read are kept as they are
        yield users
        mode = stat.S_IMODE(path.stat().st_mode) if path.exists() else 0o600
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".users-")
        with os.fdopen(fd, "w") as f:
            json.dump({"users": users}, f, indent=2, sort_keys=True)
            f.write("\n")
        os.chmod(tmp, mode & 0o770)  # never readable by others
        os.replace(tmp, path)


def add_user(path: Path, name: str, password: str, role: str) -> bool:
    """Add or update a user (hashed password) in the users file; True if the user is new.
    Updating a user ends the sessions they had; a new user (a name never added, or removed
    since) gets a new random epoch, so that no cookie of an earlier holder of the name works."""
    if not valid_name(name):
        raise ValueError(f"invalid user name {name!r}: 1-40 letters, digits, '_', '.', '-', ' '")
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}")
    if len(password) < 8:
        raise ValueError("password must be at least 8 characters")
    with _editing(path) as users:
        old = users.get(name)
        new = old is None
        gen = _generation(old) + 1 if isinstance(old, dict) else 0
        epoch = (_epoch(old) if isinstance(old, dict) else None) or secrets.token_hex(16)
        users[name] = {"role": role, "password_hash": generate_password_hash(password),
                       "generation": gen, "epoch": epoch}
    return new


def remove_user(path: Path, name: str) -> bool:
    """Remove a user (their sessions end with them); False if there was none of that name."""
    with _editing(path) as users:
        return users.pop(name, None) is not None


def end_sessions(path: Path, name: str) -> None:
    """Raise `name`'s session generation in the users file, ending the sessions they have."""
    with _editing(path) as users:
        user = users.get(name)
        if isinstance(user, dict):
            user["generation"] = _generation(user) + 1


# --- sessions and CSRF ---------------------------------------------------------------------------


def csrf_token() -> str:
    """This session's CSRF token, created on first use."""
    token = session.get("csrf")
    if not token:
        token = session["csrf"] = secrets.token_urlsafe(32)
    return token


def current_user() -> tuple[str | None, str | None]:
    """(labeler, role) of this session; (None, None) when nobody is logged in."""
    name = session.get("labeler")
    if not name:
        return None, None
    if current_app.config["NO_AUTH"]:
        return name, "reviewer"
    users: Users = current_app.extensions["users"]
    standing = users.standing(name)
    # Removed from the users file (and perhaps added again: a new epoch), logged out or given a
    # new password since logging in.
    if standing is None or (session.get("gen"), session.get("epoch")) != standing[1:]:
        return None, None
    return name, standing[0]


def log_in(name: str, role: str | None) -> None:
    session.clear()
    session["labeler"] = name
    session["csrf"] = secrets.token_urlsafe(32)
    if not current_app.config["NO_AUTH"]:
        standing = current_app.extensions["users"].standing(name)
        session["gen"], session["epoch"] = standing[1:] if standing else (0, None)
    session.permanent = True


def log_out() -> None:
    """End this user's sessions: this cookie, and any copy of it (on every device)."""
    name, _ = current_user()
    if name is not None and not current_app.config["NO_AUTH"]:
        current_app.extensions["users"].end_sessions(name)
    session.clear()


def check_login(name: Any, password: Any) -> str:
    """The role of `name` if `password` is theirs; LoginRefused (401) or Throttled (429)."""
    throttle: LoginThrottle = current_app.extensions["login_throttle"]
    address = request.remote_addr or "?"
    # The try is counted before the password is checked (and given back if it is right).
    taken = throttle.take(name if isinstance(name, str) else "?", address)
    role = (current_app.extensions["users"].check(name, password)
            if valid_name(name) and isinstance(password, str) else None)
    if role is None:
        raise LoginRefused("wrong name or password")
    throttle.succeeded(taken)
    return role


class LoginRefused(Exception):
    """A wrong name or password."""


def _check_csrf() -> None:
    if request.method in SAFE_METHODS:
        return
    sent = request.headers.get("X-CSRF-Token") or request.form.get("csrf_token", "")
    expected = session.get("csrf")
    if not expected or not sent or not hmac.compare_digest(str(sent), str(expected)):
        abort(403, "missing or wrong CSRF token: send the X-CSRF-Token from GET /api/session")


def logged_in() -> tuple[str, str]:
    """(labeler, role) in a view behind `login_required`; 401 if the session ended meanwhile."""
    name, role = current_user()
    if name is None or role is None:
        abort(401, "log in first")
    return name, role


def login_required(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Views that need a labeler: 401 JSON for the API (pages redirect, see pages.py)."""

    @wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        name, _ = current_user()
        if name is None:
            abort(401, "log in first" if not current_app.config["NO_AUTH"]
                  else "set your labeler name first: POST /api/session {\"labeler\": NAME}")
        return fn(*args, **kwargs)

    return wrapper


def init_app(app: Flask) -> None:
    app.before_request(_check_csrf)
    users = app.config["USERS_FILE"]
    app.extensions["login_throttle"] = LoginThrottle(
        Path(f"{users}.logins") if users and not app.config["NO_AUTH"] else None)

    @app.context_processor
    def _inject() -> dict[str, Any]:
        name, role = current_user()
        return {"labeler": name, "role": role, "csrf_token": csrf_token,
                "no_auth": app.config["NO_AUTH"]}


def is_loopback(host: str) -> bool:
    """True if `host` (name or address) resolves only to loopback addresses."""
    if host in ("localhost", "localhost.localdomain"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)
