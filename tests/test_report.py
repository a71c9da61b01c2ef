"""`conedata report`: one self-contained HTML page from a store or a release."""

from __future__ import annotations

import re
from html.parser import HTMLParser

from click.testing import CliRunner
from pipeline_data import broken_store, put_crop

from cli import main
from conedata import dataset, report
from conedata.build import BuildConfig, build
from conedata.schema import point_name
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
    rel = tmp_path / "release"
    build(store, rel, BuildConfig(size=48, formats=("native",)))
    out = tmp_path / "r.html"
    res = CliRunner().invoke(main, ["report", "--release", str(rel), "--out", str(out)])
    assert res.exit_code == 0, res.output
    page = out.read_text()
    check_page(page)
    # The title names the folder by its path: a folder named release read "Release release".
    assert f"<h1>Release {rel.resolve()}</h1>" in page and "Release release" not in page
    assert "release images" in page
    assert "_r090" in page or "_r180" in page or "_r270" in page  # rotated copies are shown
    data = report.from_release(rel)
    assert sum(e.status == "dropped" for e in data.entries) >= 10
    assert len(data.sizes) == sum(e.status == "labeled" for e in data.entries)
    # The release as conedata.dataset reads it (the reader train and evaluate use).
    assert sorted(e.name for e in data.images if e.split == "train") == sorted(
        dataset.load_split(rel, "train").ids)


def test_the_shape_legend_numbers_points_as_the_app_does(tmp_path, monkeypatch) -> None:
    """1-6 like the labeling keys (and point_name), not 0-5."""
    store, _ = store_with_swaps(tmp_path)
    legends: list[list[str]] = []
    png = report._png

    def keep_legend(fig):  # type: ignore[no-untyped-def]
        legend = fig.axes[0].get_legend()
        legends.append([t.get_text().split("  ")[0] for t in legend.get_texts()] if legend else [])
        return png(fig)

    monkeypatch.setattr(report, "_png", keep_legend)
    assert report.shape_plot(report.from_store(store))
    assert legends == [[point_name(i) for i in range(6)]]
    assert legends[0][0] == "1 base left" and legends[0][5] == "6 base right"


def test_report_on_something_that_is_not_a_release(tmp_path) -> None:
    (tmp_path / "x").mkdir()
    res = CliRunner().invoke(main, ["report", "--release", str(tmp_path / "x"), "--out",
                                    str(tmp_path / "r.html")])
    assert res.exit_code == 2 and "not a release" in res.output
