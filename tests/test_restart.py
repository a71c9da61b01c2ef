"""A `conedata serve` whose gunicorn master is killed (kill -9) and started again, as a
supervisor would: sessions and claims survive, because both live outside the processes (a
signed cookie whose key is kept beside the users file; claim files in the store)."""

from __future__ import annotations

import os
import signal
import socket
import time
from pathlib import Path

import requests
from test_serve import BIN, _port, running

from app.auth import add_user
from app.claims import ClaimQueue
from conedata import synth
from conedata.layout import image_key
from conedata.storage import LocalStore


def log_in(url: str, name: str) -> tuple[requests.Session, str]:
    s = requests.Session()
    token = s.get(url + "/api/session", timeout=10).json()["csrf_token"]
    r = s.post(url + "/api/session", json={"labeler": name, "password": f"{name}-password"},
               headers={"X-CSRF-Token": token}, timeout=10)
    assert r.status_code == 200, r.text
    return s, r.json()["csrf_token"]


def answering(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(1)
        return s.connect_ex(("127.0.0.1", port)) == 0


def test_sessions_and_claims_survive_a_killed_master_and_a_restart(tmp_path: Path) -> None:
    store = LocalStore(tmp_path / "store")
    crops = list(synth.generate(4, seed=8))
    for c in crops:
        store.put(image_key(c.name), c.data)
    users = tmp_path / "users.json"
    for name in ("lara", "lena"):
        add_user(users, name, f"{name}-password", "labeler")
    port, pid = _port(), []
    cmd = [str(BIN / "conedata"), "serve", "--store", str(store.root), "--users", str(users),
           "--port", str(port), "--workers", "2"]
    env = {"CONEDATA_SECRET_KEY": ""}  # the key is made once, beside the users file
    with running(cmd, port, env, pid) as url:
        lara, token = log_in(url, "lara")
        held = lara.post(url + "/api/next", headers={"X-CSRF-Token": token}, timeout=10).json()
        os.kill(pid[0], signal.SIGKILL)
        killed = time.monotonic()
        # The workers find their master gone and stop; until a supervisor restarts the
        # server, nothing answers.
        while answering(port):
            assert time.monotonic() - killed < 60, "the orphaned workers never stopped"
            time.sleep(0.1)
    with running(cmd, port, env) as url:
        # The old cookie still works, with the old CSRF token.
        assert lara.get(url + "/api/session", timeout=10).json()["labeler"] == "lara"
        # The claim is still lara's: lena is handed another crop, lara saves hers.
        claim = ClaimQueue(store).current(held["image"].removeprefix("cone_img/"))
        assert claim is not None and claim.labeler == "lara" and claim.live()
        lena, t_lena = log_in(url, "lena")
        other = lena.post(url + "/api/next", headers={"X-CSRF-Token": t_lena}, timeout=10)
        assert other.status_code == 200 and other.json()["image"] != held["image"]
        r = lena.put(url + f"/api/annotations/{held['image']}",
                     json={"status": "rejected", "reject_reason": "blurry"},
                     headers={"X-CSRF-Token": t_lena, "If-None-Match": "*"}, timeout=10)
        assert r.status_code == 409 and r.json()["claimed_by"] == "lara"
        r = lara.put(url + f"/api/annotations/{held['image']}",
                     json={"status": "rejected", "reject_reason": "blurry"},
                     headers={"X-CSRF-Token": token, "If-None-Match": "*"}, timeout=10)
        assert r.status_code == 201, r.text
