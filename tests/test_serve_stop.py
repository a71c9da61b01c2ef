"""`conedata serve` as a person runs it in a terminal: a busy port, `--port 0`, and Ctrl-C."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import time
from pathlib import Path

import requests
from test_serve import BIN

from conedata import synth
from conedata.layout import annotation_key, image_key
from conedata.schema import parse_annotation
from conedata.storage import LocalStore


def _store(root: Path) -> tuple[LocalStore, dict[str, synth.SynthCrop]]:
    store = LocalStore(root)
    crops = {image_key(c.name): c for c in synth.generate(4, seed=5)}
    for key, c in crops.items():
        store.put(key, c.data)
    return store, crops


def _body(crop: synth.SynthCrop) -> bytes:
    return json.dumps({"status": "labeled", "keypoints": crop.keypoints,
                       "visibility": crop.visibility, "color": crop.color}).encode()


def test_a_busy_port_is_one_line_and_exit_2(tmp_path: Path) -> None:
    _store(tmp_path / "store")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        out = subprocess.run([str(BIN / "conedata"), "serve", "--store", str(tmp_path / "store"),
                              "--no-auth", "--port", str(port)], capture_output=True, text=True,
                             timeout=60)
    assert out.returncode == 2, out
    assert out.stderr.strip() == (f"Error: port {port} is in use on 127.0.0.1: stop what serves "
                                  "there or pass another --port (0 picks a free one)")
    assert out.stdout == ""  # no "serving …" first, and no gunicorn lines


def test_ctrl_c_after_traffic_stops_at_once_and_finishes_the_save_in_flight(
        tmp_path: Path) -> None:
    store, crops = _store(tmp_path / "store")
    proc = subprocess.Popen([str(BIN / "conedata"), "serve", "--store", str(store.root),
                             "--no-auth", "--port", "0"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        found = re.search(r"on http://127\.0\.0\.1:(\d+) ", line)
        assert found and found.group(1) != "0", line  # --port 0 prints the port it got
        url = f"http://127.0.0.1:{found.group(1)}"
        deadline = time.monotonic() + 30
        while True:
            try:
                requests.get(url + "/api/session", timeout=5)
                break
            except requests.ConnectionError:
                assert time.monotonic() < deadline and proc.poll() is None, "did not start"
                time.sleep(0.1)
        s = requests.Session()
        token = s.get(url + "/api/session").json()["csrf_token"]
        token = s.post(url + "/api/session", json={"labeler": "ann"},
                       headers={"X-CSRF-Token": token}).json()["csrf_token"]
        got = []
        for _ in range(2):  # traffic on kept-alive connections: claims, images, a save
            image = s.post(url + "/api/next", headers={"X-CSRF-Token": token}).json()["image"]
            assert s.get(f"{url}/api/images/{image}").content == crops[image].data
            got.append(image)
        r = s.put(f"{url}/api/annotations/{got[0]}", data=_body(crops[got[0]]),
                  headers={"X-CSRF-Token": token, "If-None-Match": "*",
                           "Content-Type": "application/json"})
        assert r.status_code == 201, r.text
        # A save in flight at Ctrl-C: half its body sent before, the rest after.
        body = _body(crops[got[1]])
        cookie = "; ".join(f"{k}={v}" for k, v in s.cookies.items())
        head = (f"PUT /api/annotations/{got[1]} HTTP/1.1\r\nHost: x\r\nCookie: {cookie}\r\n"
                f"X-CSRF-Token: {token}\r\nIf-None-Match: *\r\nContent-Type: application/json"
                f"\r\nContent-Length: {len(body)}\r\nConnection: close\r\n\r\n").encode()
        with socket.create_connection(("127.0.0.1", int(found.group(1)))) as raw:
            raw.sendall(head + body[:20])
            time.sleep(0.3)
            stopped = time.monotonic()
            os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal sends
            time.sleep(0.3)
            raw.sendall(body[20:])
            raw.settimeout(10)
            answer = b""
            while chunk := raw.recv(65536):
                answer += chunk
        assert answer.startswith(b"HTTP/1.1 201"), answer[:300]
        proc.wait(timeout=30)
        took = time.monotonic() - stopped
        err = proc.stderr.read() if proc.stderr else ""
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, err
    assert "SIGKILL" not in err and "Traceback" not in err and "ERROR" not in err, err
    assert took < 5, f"stopped after {took:.1f} s:\n{err}"  # gunicorn's quick stop hung 10 s
    for image in got:  # both saves are in the store
        ann = parse_annotation(store.get(annotation_key(crops[image].name))[0])
        assert ann.labeler == "ann" and ann.keypoints == crops[image].keypoints
