"""`conedata copy`: folder <-> S3, concurrent, resumable (identical objects are skipped)."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner
from pipeline_data import good_store

from cli import main
from conedata.copy import copy
from conedata.layout import annotation_key, image_key
from conedata.schema import parse_annotation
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
    told, ticks = [], []
    res = copy(src, dst, listed=told.append, progress=ticks.append)
    assert res.copied == 3 and res.skipped == 17
    assert told == [20] and ticks == [1] * 20  # a progress bar with its total
    # The annotations the copy replaced are kept in the destination's history.
    kept = {k: v for k, v in contents(dst).items() if k.startswith("history/")}
    assert sorted(kept.values()) == sorted(b for k, b in [(keys[1], b"stale"), (key2, bytes(data))]
                                           if k.startswith("annotations/"))
    assert contents(src) == {k: v for k, v in contents(dst).items() if k not in kept}


def _bumped(store, key: str, **changes) -> bytes:
    """The annotation at `key` saved once more (the next revision), with `changes`."""
    ann = parse_annotation(store.get(key)[0])
    return ann.model_copy(update={"revision": ann.revision + 1, **changes}).to_json()


@pytest.mark.parametrize("kind", ["local", "seaweed"])
def test_copy_never_replaces_newer_work_or_a_crops_pixels(kind, request, tmp_path) -> None:
    src = LocalStore(tmp_path / "src")
    dst = LocalStore(tmp_path / "dst") if kind == "local" else request.getfixturevalue(
        "seaweed_store")
    names = [c.name for c in good_store(src, 4)]
    copy(src, dst)
    a0, a1, a3 = (annotation_key(names[i]) for i in (0, 1, 3))
    mine = _bumped(dst, a0, labeler="ana")  # saved in the bucket after the first copy
    dst.put(a0, mine)
    newer = _bumped(src, a1, labeler="ben")  # corrected in the source since
    src.put(a1, newer)
    other_pixels = bytes(src.get(image_key(names[2]))[0][:-2]) + b"\x00\xd9"
    old_pixels = dst.get(image_key(names[2]))[0]
    src.put(image_key(names[2]), other_pixels)
    dst.put(a3, b"{not json")  # no save of the app writes this
    src.put(a0, _bumped(src, a0, labeler="carl"))  # one edit here too: as new, not newer
    res = copy(src, dst)
    assert (res.copied, res.skipped, not res.failed) == (2, 4, True)
    assert dict(res.kept).keys() == {a0, image_key(names[2])}
    assert "revision 2 here, 2 in the source" in dict(res.kept)[a0]
    assert dst.get(a0)[0] == mine and dst.get(image_key(names[2]))[0] == old_pixels
    assert dst.get(a1)[0] == newer and dst.get(a3)[0] == src.get(a3)[0]
    assert "kept 2 that differ in the destination" in res.summary()


@pytest.mark.parametrize("kind", ["local", "seaweed"])
def test_a_save_that_lands_during_the_copy_is_not_overwritten(kind, request, tmp_path) -> None:
    src = LocalStore(tmp_path / "src")
    dst = LocalStore(tmp_path / "dst") if kind == "local" else request.getfixturevalue(
        "seaweed_store")
    name = good_store(src, 1)[0].name
    key = annotation_key(name)
    copy(src, dst)
    dst.put(key, b"{broken")  # would be replaced...
    src.put(key, _bumped(src, key))
    saved = _bumped(src, key, labeler="dora")  # ...but a labeler saves between read and write
    real_put = dst.put

    def put(k, data, **kw):
        if k == key and data != saved:
            real_put(k, saved)
        return real_put(k, data, **kw)

    dst.put = put
    res = copy(src, dst)
    assert res.copied == 0 and [k for k, _ in res.kept] == [key]
    assert real_put.__self__.get(key)[0] == saved


@pytest.mark.parametrize("inner", ["dst", "src"])
def test_a_folder_is_not_copied_into_itself(tmp_path, inner) -> None:
    outer = LocalStore(tmp_path / "data")
    good_store(outer, 2)
    nested = str(tmp_path / "data" / "backup")
    if inner == "src":
        good_store(LocalStore(nested), 1)  # a source must hold crops to be copied at all
    before = contents(outer)
    args = [str(tmp_path / "data"), nested] if inner == "dst" else [nested, str(tmp_path / "data")]
    res = CliRunner().invoke(main, ["copy", *args])
    assert res.exit_code == 2 and "one inside the other" in res.output
    assert contents(outer) == before
    assert (tmp_path / "data" / "backup").exists() == (inner == "src")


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
    """Bad input: exit 2 and one line naming the bucket."""
    res = CliRunner().invoke(main, ["copy", "s3://no-such-bucket-xyz/p", str(tmp_path / "d"),
                                    "--endpoint-url", seaweed_endpoint])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert "no-such-bucket-xyz" in res.output


@pytest.mark.parametrize("kind", ["moto", "seaweed"])
def test_copy_create_bucket_makes_the_missing_bucket_once(kind, request, tmp_path) -> None:
    """Without --create-bucket a missing bucket is named with the flag that makes it; with it, the
    bucket is made (said once), and a second run finds it and skips what is there."""
    endpoint = request.getfixturevalue(f"{kind}_endpoint")
    good_store(LocalStore(tmp_path / "src"), 3)
    bucket = f"made-{tmp_path.name[-8:].lower().replace('_', '-')}"
    args = ["copy", str(tmp_path / "src"), f"s3://{bucket}/v1", "--endpoint-url", endpoint]
    runner = CliRunner()
    res = runner.invoke(main, args)
    assert res.exit_code == 2, res.output
    assert res.output.strip().endswith("--create-bucket` or your S3's own tools")
    res = runner.invoke(main, [*args, "--create-bucket"])
    assert res.exit_code == 0, res.output
    assert f"made bucket {bucket} at {endpoint}" in res.output and "copied 6 objects" in res.output
    res = runner.invoke(main, [*args, "--create-bucket"])
    assert res.exit_code == 0 and "made bucket" not in res.output and "skipped 6" in res.output
    assert contents(S3Store(s3_client(endpoint), bucket, "v1")) == contents(LocalStore(tmp_path / "src"))
