"""The app served from a thread on a free loopback port, and the label page driven through
Playwright: what the browser tests and `bench/bench_model.py` share."""

from __future__ import annotations

import contextlib
import socket
import threading
from typing import Any

from werkzeug.serving import ThreadedWSGIServer, make_server

from conedata import synth
from conedata.layout import image_key

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


class LiveServer:
    """The app under werkzeug in a thread; stop() really drops every open connection."""

    def __init__(self, app: Any) -> None:
        self.app = app
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self._srv: ThreadedWSGIServer | None = None
        self._socks: list[socket.socket] = []

    @property
    def running(self) -> bool:
        return self._srv is not None

    def start(self) -> None:
        srv = make_server("127.0.0.1", self.port, self.app, threaded=True)
        assert isinstance(srv, ThreadedWSGIServer)
        socks = self._socks
        orig = srv.process_request

        def track(request: Any, client_address: Any) -> None:
            socks.append(request)
            orig(request, client_address)

        srv.process_request = track  # type: ignore[method-assign]
        srv.daemon_threads = True
        self._srv = srv
        threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05},
                         daemon=True).start()

    def stop(self) -> None:
        assert self._srv is not None
        self._srv.shutdown()
        self._srv.server_close()
        for s in self._socks:  # keep-alive connections too: the server is really gone
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
        self._socks.clear()
        self._srv = None


def wait_crop(page: Any, other_than: str | None = None) -> str:
    """Wait until the labeling page shows a crop (other than `other_than`); its image key."""
    page.wait_for_function(
        "(prev) => { const c = window.__labeler && window.__labeler.crop;"
        " return c && c.width && c.image !== prev && document.getElementById('crop').complete; }",
        arg=other_than, timeout=10000)
    return str(page.evaluate("() => window.__labeler.crop.image"))


def crop_of(crops: list[synth.SynthCrop], image: str) -> synth.SynthCrop:
    return next(c for c in crops if image_key(c.name) == image)


def screen_point(page: Any, crop: synth.SynthCrop, x: float, y: float) -> tuple[float, float]:
    box = page.locator("#crop").bounding_box()
    return box["x"] + x / crop.width * box["width"], box["y"] + y / crop.height * box["height"]
