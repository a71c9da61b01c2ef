"""A missing or mistyped store is bad input (exit 2, one line), never an empty store (issue 15.1);
`report --store` counts what a build keeps (issue 15.4)."""

from __future__ import annotations

import uuid
from pathlib import Path

import pytest
from click.testing import CliRunner
from pipeline_data import broken_store, good_store

from cli import main
from conedata import report
from conedata.build import BuildConfig, build
from conedata.storage import (
    LocalStore,
    NotAStore,
    S3Store,
    Store,
    open_store,
    require_data,
    s3_client,
)

SECRET = {"CONEDATA_SECRET_KEY": "store-check-secret-0123456789abcdef"}
KINDS = ["local", "moto", pytest.param("seaweed", marks=pytest.mark.s3real)]


def commands(url: str, tmp_path: Path) -> dict[str, list[str]]:
    """Every command that reads an existing store, on `url`."""
    return {
        "validate": ["validate", "--store", url, "--strict"],
        "build": ["build", "--store", url, "--out", str(tmp_path / "release")],
        "report": ["report", "--store", url, "--out", str(tmp_path / "r.html")],
        "copy": ["copy", url, str(tmp_path / "copy")],
        "serve": ["serve", "--store", url, "--no-auth", "--port", "0"],
    }


def endpoint_of(kind: str, request: pytest.FixtureRequest) -> str | None:
    return None if kind == "local" else request.getfixturevalue(f"{kind}_endpoint")


def missing_stores(kind: str, tmp_path: Path, endpoint: str | None) -> list[tuple[str, str]]:
    """(url, what the error says) of stores that are not there, for one kind of store."""
    if kind == "local":
        (tmp_path / "empty").mkdir()
        (tmp_path / "other" / "photos").mkdir(parents=True)
        (tmp_path / "a-file").write_text("x")
        return [(str(tmp_path / "nonexistent"), "does not exist"),
                (str(tmp_path / "a-file"), "is not a folder"),
                (str(tmp_path / "empty"), "holds neither cone_img/ nor annotations/"),
                (str(tmp_path / "other"), "holds neither cone_img/ nor annotations/")]
    bucket = f"chk-{uuid.uuid4().hex[:12]}"
    client = s3_client(endpoint)
    client.create_bucket(Bucket=bucket)
    good_store(S3Store(client, bucket, "ds"), 2)
    return [(f"s3://{bucket}/ds-typo", "holds neither cone_img/ nor annotations/"),
            (f"s3://{bucket}", "holds neither cone_img/ nor annotations/"),  # the data is under ds/
            (f"s3://no-such-{bucket}/ds", "does not exist")]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("command", ["validate", "build", "report", "copy", "serve"])
def test_a_missing_store_is_a_one_line_error(kind: str, command: str, tmp_path: Path,
                                             request: pytest.FixtureRequest) -> None:
    endpoint = endpoint_of(kind, request)
    env = {**SECRET, **({"AWS_ENDPOINT_URL": endpoint} if endpoint else {})}
    for url, says in missing_stores(kind, tmp_path, endpoint):
        r = CliRunner().invoke(main, commands(url, tmp_path)[command], env=env)
        assert r.exit_code == 2, (url, r.output)
        assert says in r.output and "Traceback" not in r.output, (url, r.output)
        assert len(r.output.strip().splitlines()) == 1, r.output
        assert not (tmp_path / "release").exists() and not (tmp_path / "copy").exists()
        assert not (tmp_path / "r.html").exists()


@pytest.mark.parametrize("kind", KINDS)
def test_a_store_with_data_is_accepted(kind: str, tmp_path: Path,
                                       request: pytest.FixtureRequest) -> None:
    """The same commands go on once the store holds crops (only images, or only annotations)."""
    endpoint = endpoint_of(kind, request)
    if kind == "local":
        url, store = str(tmp_path / "s"), LocalStore(tmp_path / "s")
    else:
        bucket = f"chk-{uuid.uuid4().hex[:12]}"
        s3_client(endpoint).create_bucket(Bucket=bucket)
        url, store = f"s3://{bucket}/ds", S3Store(s3_client(endpoint), bucket, "ds")
    env = {**SECRET, **({"AWS_ENDPOINT_URL": endpoint} if endpoint else {})}
    good_store(store, 3)
    for command in ("validate", "report", "copy"):
        r = CliRunner().invoke(main, commands(url, tmp_path)[command], env=env)
        assert r.exit_code == 0, (command, r.output)
    assert sorted(LocalStore(tmp_path / "copy").list()) == sorted(store.list())
    for key in [k for k in store.list() if k.startswith("cone_img/")]:
        store.delete(key)
    require_data(store)  # annotations alone still make a store (of labels without images)


def test_creating_commands_may_make_the_store(tmp_path: Path) -> None:
    """demo and copy's destination make a store that is not there yet."""
    r = CliRunner().invoke(main, ["demo", "--out", str(tmp_path / "new"), "--count", "4"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["copy", str(tmp_path / "new"), str(tmp_path / "newer" / "x")])
    assert r.exit_code == 0, r.output
    assert sorted(LocalStore(tmp_path / "newer" / "x").list()) == sorted(
        LocalStore(tmp_path / "new").list())


def test_open_store_checks_only_when_asked(tmp_path: Path) -> None:
    assert isinstance(open_store(tmp_path / "nope"), LocalStore)
    with pytest.raises(NotAStore, match="does not exist"):
        open_store(tmp_path / "nope", existing=True)


def labelled_names(data: report.Data) -> set[str]:
    return {e.name for e in data.entries if e.status == "labeled"}


def test_store_report_counts_what_the_build_keeps(tmp_path: Path, store: Store) -> None:
    crops, expected = broken_store(store, good=12)
    data = report.from_store(store)
    release = build(store, tmp_path / "rel", BuildConfig(size=48, formats=("native",)))
    kept = report.from_release(tmp_path / "rel")
    assert len(labelled_names(data)) == len(labelled_names(kept)) == len(crops)
    assert labelled_names(data) == {c.name for c in crops}
    dropped = {e.name: e.reason for e in data.entries if e.status == "dropped"}
    # The image problems only reading the image shows, each under validate's reason.
    assert dropped == {"bad_truncated.jpg": "undecodable_image", "bad_text.jpg": "undecodable_image",
                       "bad_huge.png": "image_too_large", "bad_size.jpg": "size_mismatch",
                       "bad_tiny.jpg": "too_small", "zz_dup.jpg": "duplicate_image",
                       "bad_missing.jpg": "missing_image"}, dropped
    assert release is not None
    page = report.render(data)
    assert f"<b>{len(crops)}</b><span>labelled crops" in page
