"""What the browser tests share (a pytest plugin, registered in conftest.py): one Chromium for the
session, the app on a free port, pages opened on it (as a no-auth labeler or through the login
form), and the helpers that find a crop on the page and click on it (the server and the helpers
bench/bench_model.py uses too are app/live.py's).

The labeling pages' tests get `crops`, `page_store` (a folder store of those crops) and `server`
(the app on it, no auth); a module whose page needs other data overrides any of the three.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from app import create_app
from app.live import (  # noqa: F401 (the browser tests import them from here too)
    ARGS,
    CHROMIUM,
    LiveServer,
    crop_of,
    screen_point,
    wait_crop,
)
from conedata import synth
from conedata.layout import annotation_key, image_key
from conedata.schema import parse_annotation
from conedata.storage import LocalStore

SECRET = "browser-test-key-0123456789"
LAPTOP = (1366, 768)


# --- fixtures ---------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    """One headless Chromium for every browser test; each page gets its own context."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


@pytest.fixture
def live_server() -> Iterator[Callable[[dict[str, Any]], LiveServer]]:
    """Start `create_app(config)` on a free port (the test's secret key unless given); every
    server started is stopped after the test."""
    started: list[LiveServer] = []

    def start(config: dict[str, Any]) -> LiveServer:
        srv = LiveServer(create_app({"SECRET_KEY": SECRET, **config}))
        srv.start()
        started.append(srv)
        return srv

    yield start
    for srv in started:
        if srv.running:
            srv.stop()


@pytest.fixture
def crops() -> list[synth.SynthCrop]:
    return list(synth.generate(6, seed=11))


@pytest.fixture
def page_store(tmp_path: Path, crops: list[synth.SynthCrop]) -> LocalStore:
    """A folder store of `crops`, none labelled yet."""
    st = LocalStore(tmp_path / "store")
    for c in crops:
        st.put(image_key(c.name), c.data)
    return st


@pytest.fixture
def server(page_store: LocalStore,
           live_server: Callable[[dict[str, Any]], LiveServer]) -> LiveServer:
    """The app on `page_store`, no login (a name is asked on the page)."""
    return live_server({"STORE": page_store, "NO_AUTH": True})


# --- pages --------------------------------------------------------------------------------------


def new_page(browser: Any, width: int = LAPTOP[0], height: int = LAPTOP[1], **context: Any) -> Any:
    """A page in a fresh context; the script errors it raises collect in `page.errors`."""
    page = browser.new_context(viewport={"width": width, "height": height}, **context).new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.errors = errors
    return page


def open_page(browser: Any, server: LiveServer, *, width: int = 1280, height: int = 800,
              path: str = "/label", name: str = "masha") -> Any:
    """The labeling page on a no-auth server, the name given, the first crop shown."""
    page = new_page(browser, width, height)
    page.goto(server.url + path)
    if name:
        page.fill("#name-input", name)
        page.click("#name-form button")
    wait_crop(page)
    return page


def log_in(browser: Any, server: LiveServer, name: str, path: str,
           viewport: tuple[int, int] = LAPTOP) -> Any:
    """`path` behind the login form, as `name` (whose password is `<name>-password`)."""
    page = new_page(browser, *viewport)
    page.goto(f"{server.url}/login?next={path}")
    page.fill("input[name=username]", name)
    page.fill("input[name=password]", f"{name}-password")
    page.click("form button")
    page.wait_for_url(lambda url: path.split("?")[0] in url and "/login" not in url)
    return page


def image_point(page: Any, crop: synth.SynthCrop, sx: float, sy: float) -> tuple[float, float]:
    box = page.locator("#crop").bounding_box()
    return (sx - box["x"]) / box["width"] * crop.width, (sy - box["y"]) / box["height"] * crop.height


def click_image(page: Any, crop: synth.SynthCrop, x: float, y: float, **kw: Any) -> tuple[float, float]:
    """Click at image position (x, y); return the image position the click really hit."""
    sx, sy = screen_point(page, crop, x, y)
    hit = image_point(page, crop, sx, sy)  # before the click: the sixth one opens the next crop
    page.mouse.click(sx, sy, **kw)
    return hit


def wait_saved(store: LocalStore, image: str, timeout: float = 10.0, revision: int = 1) -> Any:
    """The annotation of `image` once its revision reaches `revision`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            ann = parse_annotation(store.get(annotation_key(image))[0])
            if ann.revision >= revision:
                return ann
        except KeyError:
            pass
        time.sleep(0.05)
    raise AssertionError(f"{image} was not saved within {timeout}s")
