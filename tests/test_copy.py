"""`conedata copy`: folder <-> S3, concurrent, resumable (identical objects are skipped)."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner
from pipeline_data import good_store

from cli import main
from conedata.copy import copy
from conedata.storage import LocalStore, S3Store, s3_client


def contents(store) -> dict[str, bytes]:
    return {k: store.get(k)[0] for k in store.list("")}


@pytest.mark.parametrize("kind", ["moto", "seaweed"])
def test_folder_to_s3_and_back(kind, request, tmp_path) -> None:
    s3 = request.getfixturevalue(f"{kind}_store")
    src = LocalStore(tmp_path / "src")
    good_store(src, 12)
    src.put("claims/x.jpg.json", b"{}")
    first = copy(src, s3)
    assert first.copied == 24 and first.skipped == 0 and not first.failed
    assert "claims/x.jpg.json" not in set(s3.list(""))
    again = copy(src, s3)
    assert again.copied == 0 and again.skipped == 24
    back = LocalStore(tmp_path / "back")
    assert copy(s3, back).copied == 24
    assert copy(s3, back).skipped == 24
    want = {k: v for k, v in contents(src).items() if not k.startswith("claims/")}
    assert contents(back) == want == contents(s3)


def test_resume_copies_only_what_is_missing_or_changed(tmp_path) -> None:
    src, dst = LocalStore(tmp_path / "a"), LocalStore(tmp_path / "b")
    good_store(src, 10)
    copy(src, dst)
    keys = sorted(dst.list(""))
    dst.delete(keys[0])  # an interrupted copy
    dst.put(keys[1], b"stale")  # a changed object
    key2 = keys[2]
    data = bytearray(dst.get(key2)[0])
    data[-3] ^= 0xFF  # same size, different bytes
    dst.put(key2, bytes(data))
    res = copy(src, dst)
    assert res.copied == 3 and res.skipped == 17
    assert contents(src) == contents(dst)


def test_cli_copy_between_real_s3_buckets_and_folders(seaweed_endpoint, tmp_path) -> None:
    src = LocalStore(tmp_path / "src")
    good_store(src, 6)
    bucket = f"copy-{tmp_path.name[-8:].lower().replace('_', '-')}"
    s3_client(seaweed_endpoint).create_bucket(Bucket=bucket)
    runner = CliRunner()
    res = runner.invoke(main, ["copy", str(tmp_path / "src"), f"s3://{bucket}/v1",
                               "--endpoint-url", seaweed_endpoint])
    assert res.exit_code == 0, res.output
    assert "copied 12 objects" in res.output
    res = runner.invoke(main, ["copy", str(tmp_path / "src"), f"s3://{bucket}/v1",
                               "--endpoint-url", seaweed_endpoint])
    assert "copied 0 objects" in res.output and "skipped 12" in res.output
    s3 = S3Store(s3_client(seaweed_endpoint), bucket, "v1")
    assert contents(s3) == contents(src)


def test_cli_copy_from_a_missing_bucket_is_a_clear_error(seaweed_endpoint, tmp_path: Path) -> None:
    res = CliRunner().invoke(main, ["copy", "s3://no-such-bucket-xyz/p", str(tmp_path / "d"),
                                    "--endpoint-url", seaweed_endpoint])
    assert res.exit_code == 1 and "Traceback" not in res.output
    assert "no-such-bucket-xyz" in res.output
