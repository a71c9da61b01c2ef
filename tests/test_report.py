"""`conedata report`: one self-contained HTML page from a store or a release."""

from __future__ import annotations

import re
from html.parser import HTMLParser

from click.testing import CliRunner
from pipeline_data import broken_store, put_crop

from cli import main
from conedata import report
from conedata.build import BuildConfig, build
from conedata.storage import LocalStore


class Links(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.refs: list[str] = []
        self.tags: list[str] = []

    def handle_starttag(self, tag, attrs) -> None:  # type: ignore[no-untyped-def]
        self.tags.append(tag)
        self.refs += [v or "" for k, v in attrs if k in ("src", "href")]


def check_page(text: str) -> Links:
    p = Links()
    p.feed(text)
    assert p.refs and all(r.startswith("data:image/") for r in p.refs)  # nothing external
    assert "http://" not in text and "https://" not in text
    return p


def store_with_swaps(tmp_path) -> tuple[LocalStore, str]:
    store = LocalStore(tmp_path / "s")
    crops, _ = broken_store(store, good=20)
    put_crop(store, crops[3], keypoints=[list(p) for p in reversed(crops[3].keypoints)])
    return store, crops[3].name


def test_store_report(tmp_path) -> None:
    store, crops_swapped = store_with_swaps(tmp_path)
    data = report.from_store(store)
    page = report.render(data)
    p = check_page(page)
    for title in ["Counts", "Mean cone shape", "Random train crops", "Worst geometry scores"]:
        assert title in page
    assert p.tags.count("img") >= 2 + 8
    worst = report.worst(data)
    assert worst[0].name == crops_swapped and "left_right_swap" in worst[0].warnings
    assert re.search(r"<b>\d+</b><span>labelled crops", page)


def test_release_report_through_the_cli(tmp_path) -> None:
    store, _ = store_with_swaps(tmp_path)
    build(store, tmp_path / "rel", BuildConfig(size=48, formats=("native",)))
    out = tmp_path / "r.html"
    res = CliRunner().invoke(main, ["report", "--release", str(tmp_path / "rel"), "--out", str(out)])
    assert res.exit_code == 0, res.output
    page = out.read_text()
    check_page(page)
    assert "Release rel" in page and "release images" in page
    assert "_r090" in page or "_r180" in page or "_r270" in page  # rotated copies are shown
    data = report.from_release(tmp_path / "rel")
    assert sum(e.status == "dropped" for e in data.entries) >= 10
    assert len(data.sizes) == sum(e.status == "labeled" for e in data.entries)


def test_report_on_something_that_is_not_a_release(tmp_path) -> None:
    (tmp_path / "x").mkdir()
    res = CliRunner().invoke(main, ["report", "--release", str(tmp_path / "x"), "--out",
                                    str(tmp_path / "r.html")])
    assert res.exit_code == 1 and "not a release" in res.output
