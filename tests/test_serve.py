"""`conedata serve`, also as the Dockerfile runs it, as real processes."""

from __future__ import annotations

import contextlib
import http.client
import json
import os
import re
import shutil
import socket
import stat
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import requests

from app import serve, worker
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


def dockerfile() -> tuple[dict[str, str], list[str]]:
    """The environment (ENV) and command (CMD) the Dockerfile gives its container."""
    text = (Path(__file__).resolve().parent.parent / "Dockerfile").read_text()
    lines = " ".join(line.strip().rstrip("\\") for line in text.splitlines()
                     if not line.startswith("#")).replace("  ", " ")
    env = dict(re.findall(r"(CONEDATA_\w+)=(\S+)", lines.split("ENV", 1)[1].split("WORKDIR")[0]))
    cmd = json.loads(lines.split("CMD", 1)[1])
    assert cmd[0] == "conedata" and env, (env, cmd)
    return env, [str(BIN / "conedata"), *cmd[1:]]


def container_env(config: Path, **more: str) -> dict[str, str]:
    """The Dockerfile's environment with /config at `config`, as a container would have it."""
    env, _ = dockerfile()
    env = {k: v.replace("/config", str(config)) for k, v in env.items()}
    env.pop("CONEDATA_SECRET_KEY", None)
    return {**env, "CONEDATA_SECRET_KEY": "", **more}


def start_up(cmd: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    """Run a server that must refuse to start; its exit code and output."""
    return subprocess.run(cmd, env={**os.environ, **env}, capture_output=True, text=True,
                          timeout=60)


def shared_dir() -> Path:
    """A folder another user can enter (pytest's tmp_path is private to this one)."""
    path = Path(tempfile.mkdtemp(prefix="conedata-docker-"))
    path.chmod(0o755)
    return path


def test_the_dockerfile_command_serves_with_users(moto_endpoint: str) -> None:
    s3_client(moto_endpoint).create_bucket(Bucket="dock")
    store = S3Store(s3_client(moto_endpoint), "dock", "v1")
    crops = list(synth.generate(2, seed=4))
    for c in crops:
        store.put(image_key(c.name), c.data)
    config = shared_dir()
    try:
        add_user(config / "users.json", "dock", "docker-pass", "labeler")  # mode 0600
        port = _port()
        env = container_env(config, CONEDATA_STORE="s3://dock/v1",
                            CONEDATA_ENDPOINT_URL=moto_endpoint, CONEDATA_HOST="127.0.0.1",
                            CONEDATA_PORT=str(port))
        _, cmd = dockerfile()
        with running(cmd, port, env) as url:
            round_trip(url, store, crops, {"labeler": "dock", "password": "docker-pass"})
        assert stat.S_IMODE((config / "secret_key").stat().st_mode) == 0o600
    finally:
        shutil.rmtree(config)


def _unreadable(path: Path) -> list[str]:
    """Make `path` unreadable to the server as a host's 0600 file is to the container's user;
    the command prefix that runs the server so. As root (CI): the file belongs to another uid
    and the server runs without root's power to read any file."""
    if os.getuid() != 0:
        path.chmod(0)
        return []
    os.chown(path, 10001, 10001)
    return ["setpriv", "--bounding-set=-dac_override,-dac_read_search"]


@pytest.mark.parametrize("case, needle", [
    ("unreadable users file", "is not readable by this server (uid"),
    ("no users file", "does not exist"),
    ("users not set", "pass --users FILE or CONEDATA_USERS"),
    ("no auth in the container", "only allowed on a loopback address, not '0.0.0.0'"),
    ("weak key", "CONEDATA_SECRET_KEY is too weak"),
    ("empty users file", "has no users"),
])
def test_the_container_refuses_to_start_with_one_line(case: str, needle: str) -> None:
    config = shared_dir()
    try:
        users = config / "users.json"
        add_user(users, "dock", "docker-pass", "labeler")
        env = container_env(config, CONEDATA_STORE=str(one_crop_store(config / "data")))
        prefix: list[str] = []
        if case == "unreadable users file":
            prefix = _unreadable(users)
        elif case == "no users file":
            users.unlink()
        elif case == "users not set":
            env.pop("CONEDATA_USERS")
        elif case == "no auth in the container":
            env = {**env, "CONEDATA_NO_AUTH": "1", "CONEDATA_USERS": ""}
        elif case == "weak key":
            env["CONEDATA_SECRET_KEY"] = "changeme"
        elif case == "empty users file":
            users.write_text("")
        _, cmd = dockerfile()
        r = start_up(prefix + cmd, env)
        assert r.returncode == 2, (r.returncode, r.stdout[-2000:], r.stderr[-2000:])
        assert r.stdout == "" and r.stderr.count("\n") == 1 and needle in r.stderr, r.stderr
    finally:
        shutil.rmtree(config)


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


def test_slow_clients_do_not_stall_the_server(tmp_path: Path) -> None:
    port = _port()
    one_crop_store(tmp_path / "store")
    cmd = [str(BIN / "conedata"), "serve", "--store", str(tmp_path / "store"), "--no-auth",
           "--port", str(port), "--workers", "2"]
    with running(cmd, port, {"CONEDATA_SECRET_KEY": "serve-test-secret-0123456789abcdef"}) as url:
        def opened(first: bytes) -> socket.socket:
            s = socket.create_connection(("127.0.0.1", port))
            if first:
                s.sendall(first)
            return s

        # A labeler on bad Wi-Fi, many times over: connections that send nothing, half a
        # request head, or a head and half its body, and then nothing more.
        idle = [opened(b"") for _ in range(4)]
        heads = [opened(b"GET /api/template HTTP/1.1\r\nHost: x\r\n") for _ in range(4)]
        bodies = [opened(b"POST /api/session HTTP/1.1\r\nHost: x\r\nContent-Type: "
                         b"application/json\r\nContent-Length: 1000\r\n\r\n{\"labeler\":")
                  for _ in range(4)]
        started = time.monotonic()
        time.sleep(0.3)
        for _ in range(10):  # everyone else is answered meanwhile, at once
            t = time.monotonic()
            assert requests.get(url + "/api/template", timeout=5).status_code == 200
            assert time.monotonic() - t < 1.0
        # A preconnected socket is still served when its request comes.
        idle[0].sendall(b"GET /api/template HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        idle[0].settimeout(10)
        assert idle[0].recv(12) == b"HTTP/1.1 200"
        # The stalled ones are cut off once they pause longer than the keep-alive time.
        for s in heads + bodies:
            s.settimeout(30)
            assert s.recv(100) == b""
        assert time.monotonic() - started < serve.KEEPALIVE + 3
        # One that keeps trickling is answered 408 once the request is older than its limit.
        trickle = opened(b"POST /api/session HTTP/1.1\r\nHost: x\r\nContent-Length: 100\r\n\r\n")
        started = time.monotonic()
        answer = b""
        while not answer and time.monotonic() - started < worker.REQUEST_TIMEOUT + 5:
            trickle.sendall(b" ")
            trickle.settimeout(1.5)
            with contextlib.suppress(TimeoutError):
                answer = trickle.recv(4096)
        assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
        assert worker.REQUEST_TIMEOUT <= time.monotonic() - started < worker.REQUEST_TIMEOUT + 3
        trickle.close()
        for s in idle + heads + bodies:
            s.close()


def test_each_server_runs_without_a_shared_control_socket(tmp_path: Path) -> None:
    # gunicornc's socket is one path per user by default: stopping one server deleted the one
    # another server used.
    home = tmp_path / "home"
    home.mkdir()
    env = {"CONEDATA_SECRET_KEY": "serve-test-secret-0123456789abcdef", "HOME": str(home),
           "XDG_RUNTIME_DIR": str(home)}
    ports = [_port(), _port()]
    for i in range(2):
        one_crop_store(tmp_path / f"s{i}")
    cmds = [[str(BIN / "conedata"), "serve", "--store", str(tmp_path / f"s{i}"), "--no-auth",
             "--port", str(p), "--workers", "1"] for i, p in enumerate(ports)]
    with running(cmds[0], ports[0], env) as one:
        with running(cmds[1], ports[1], env) as two:
            assert requests.get(two + "/api/template", timeout=10).status_code == 200
        assert requests.get(one + "/api/template", timeout=10).status_code == 200
        assert not list(home.rglob("*.ctl")), list(home.rglob("*"))
