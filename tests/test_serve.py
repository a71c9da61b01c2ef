"""`conedata serve` and the Dockerfile's `gunicorn 'app:create_app()'` as real processes."""

from __future__ import annotations

import contextlib
import http.client
import os
import socket
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import requests

from app.auth import add_user
from conedata import synth
from conedata.layout import annotation_key, image_key
from conedata.schema import parse_annotation
from conedata.storage import LocalStore, S3Store, Store, s3_client

BIN = Path(sys.executable).parent


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def running(cmd: list[str], port: int, env: dict[str, str],
            pid: list[int] | None = None) -> Iterator[str]:
    """The server `cmd` until the block ends; its process id is appended to `pid`."""
    proc = subprocess.Popen(cmd, env={**os.environ, **env}, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True,
                            cwd=Path(__file__).resolve().parent.parent)
    url = f"http://127.0.0.1:{port}"
    if pid is not None:
        pid.append(proc.pid)
    try:
        deadline = time.monotonic() + 30
        while True:
            if proc.poll() is not None:
                raise AssertionError(proc.stdout.read().decode()[-3000:])
            try:
                requests.get(url + "/api/session", timeout=5)
                break
            except requests.RequestException:  # not up yet, or busy starting
                assert time.monotonic() < deadline, "server did not start"
                time.sleep(0.1)
        yield url
    finally:
        proc.terminate()
        try:
            out, _ = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        assert b"Traceback" not in out, out.decode()[-3000:]


def round_trip(url: str, store: Store, crops: list[synth.SynthCrop], login: dict[str, str]) -> None:
    s = requests.Session()
    token = s.get(url + "/api/session").json()["csrf_token"]
    r = s.post(url + "/api/session", json=login, headers={"X-CSRF-Token": token})
    assert r.status_code == 200, r.text
    token = r.json()["csrf_token"]
    got = s.post(url + "/api/next", headers={"X-CSRF-Token": token}).json()
    crop = next(c for c in crops if image_key(c.name) == got["image"])
    assert s.get(url + got["url"]).content == crop.data
    body = {"status": "labeled", "keypoints": crop.keypoints, "visibility": crop.visibility,
            "color": crop.color}
    r = s.put(f"{url}/api/annotations/{got['image']}", json=body,
              headers={"X-CSRF-Token": token, "If-None-Match": "*"})
    assert r.status_code == 201, r.text
    ann = parse_annotation(store.get(annotation_key(crop.name))[0])
    assert ann.labeler == login["labeler"] and ann.width == crop.width
    # A served app drops the claim of a saved crop in its housekeeping thread.
    deadline = time.monotonic() + 10
    while store.etag(f"claims/{crop.name}.json") and time.monotonic() < deadline:
        time.sleep(0.05)
    assert store.etag(f"claims/{crop.name}.json") is None
    assert s.get(url + "/label").status_code == 200


def test_conedata_serve_with_users(tmp_path: Path) -> None:
    store = LocalStore(tmp_path / "store")
    crops = list(synth.generate(3, seed=2))
    for c in crops:
        store.put(image_key(c.name), c.data)
    users = tmp_path / "users.json"
    add_user(users, "lara", "labeler-pass", "labeler")
    port = _port()
    env = {"CONEDATA_SECRET_KEY": ""}
    with running([str(BIN / "conedata"), "serve", "--store", str(store.root), "--users",
                  str(users), "--port", str(port), "--workers", "2"], port, env) as url:
        anon = requests.post(url + "/api/next")
        assert anon.status_code == 403  # no CSRF token, no session
        round_trip(url, store, crops, {"labeler": "lara", "password": "labeler-pass"})
    secret = Path(str(users) + ".secret")
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600


def test_dockerfile_command_reads_the_environment(tmp_path: Path, moto_endpoint: str) -> None:
    s3_client(moto_endpoint).create_bucket(Bucket="dock")
    store = S3Store(s3_client(moto_endpoint), "dock", "v1")
    crops = list(synth.generate(2, seed=4))
    for c in crops:
        store.put(image_key(c.name), c.data)
    port = _port()
    env = {"CONEDATA_STORE": "s3://dock/v1", "CONEDATA_ENDPOINT_URL": moto_endpoint,
           "CONEDATA_NO_AUTH": "1", "CONEDATA_SECRET_FILE": str(tmp_path / "key")}
    cmd = [str(BIN / "gunicorn"), "--bind", f"127.0.0.1:{port}", "--workers", "2",
           "--worker-class", "app.serve.Worker", "--threads", "4", "app:create_app()"]
    with running(cmd, port, env) as url:
        round_trip(url, store, crops, {"labeler": "dock"})


def connections_per_worker(master: int, port: int) -> list[int]:
    """Established connections to `port` that each gunicorn worker of `master` holds."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "01" and int(f[1].rsplit(":", 1)[1], 16) == port:  # 01: ESTABLISHED
                inodes.add(f"socket:[{f[9]}]")
    counts = []
    for child in Path(f"/proc/{master}/task/{master}/children").read_text().split():
        n = 0
        for fd in Path(f"/proc/{child}/fd").iterdir():
            with contextlib.suppress(OSError):
                n += os.readlink(fd) in inodes
        counts.append(n)
    return counts


def one_crop_store(root: Path) -> Path:
    """A store holding one crop: `conedata serve` refuses a store that holds nothing."""
    crop = next(iter(synth.generate(1, seed=3)))
    LocalStore(root).put(image_key(crop.name), crop.data)
    return root


def test_workers_share_the_connections_and_close_each_after_100_requests(tmp_path: Path) -> None:
    port, pid = _port(), []
    one_crop_store(tmp_path / "store")
    cmd = [str(BIN / "conedata"), "serve", "--store", str(tmp_path / "store"), "--no-auth",
           "--port", str(port), "--workers", "2", "--threads", "2"]
    with running(cmd, port, {"CONEDATA_SECRET_KEY": "serve-test-secret-0123456789abcdef"},
                 pid) as url:
        conns = []
        for _ in range(20):  # twenty labelers' browsers, each keeping its connection open
            c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
            c.request("GET", "/api/session")
            assert c.getresponse().read()
            conns.append(c)
        deadline = time.monotonic() + 10
        while sum(counts := connections_per_worker(pid[0], port)) < 20:
            assert time.monotonic() < deadline, counts
            time.sleep(0.05)
        assert len(counts) == 2 and max(counts) - min(counts) <= 2, counts
        # Every 100th answer on a connection closes it, so a client moves to a worker with room.
        c = conns[0]
        answers = []
        for _ in range(99):
            c.request("GET", "/api/template")
            r = c.getresponse()
            r.read()
            answers.append(r.getheader("Connection"))
        assert answers[:98] == ["keep-alive"] * 98 and answers[98] == "close", answers[-3:]
        assert requests.get(url + "/api/template", timeout=10).status_code == 200
        for c in conns:
            c.close()


def test_idle_connections_do_not_hold_the_threads(tmp_path: Path) -> None:
    port = _port()
    one_crop_store(tmp_path / "store")
    cmd = [str(BIN / "conedata"), "serve", "--store", str(tmp_path / "store"), "--no-auth",
           "--port", str(port), "--workers", "2", "--threads", "1"]
    with running(cmd, port, {"CONEDATA_SECRET_KEY": "serve-test-secret-0123456789abcdef"}) as url:
        # Browsers open connections ahead and may send nothing on them for a while; here four,
        # more than the server's two threads.
        idle = [socket.create_connection(("127.0.0.1", port)) for _ in range(4)]
        time.sleep(0.2)
        t = time.monotonic()
        for _ in range(5):
            assert requests.get(url + "/api/template", timeout=10).status_code == 200
        assert time.monotonic() - t < 2.0  # gunicorn's own wait for first bytes is 5 s
        # A preconnected socket is still served when its request comes.
        idle[0].sendall(b"GET /api/template HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        idle[0].settimeout(10)
        assert idle[0].recv(12) == b"HTTP/1.1 200"
        for s in idle:
            s.close()
