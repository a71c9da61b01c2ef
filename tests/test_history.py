"""history/: every replaced annotation version is kept (app saves, copy) and `restore` puts one back."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner
from pipeline_data import good_store
from test_api import Labeler, make_app

from cli import main
from conedata.copy import copy
from conedata.labels import history, write
from conedata.labels.refusals import Conflict
from conedata.layout import annotation_key, image_key
from conedata.schema import parse_annotation
from conedata.storage import LocalStore, Store


def _save(store: Store, name: str, **changes: object) -> bytes:
    """Replace the annotation as every writer must: keep the old version, then write on its ETag."""
    old, etag = store.get(annotation_key(name))
    ann = parse_annotation(old)
    new = ann.model_copy(update={"revision": ann.revision + 1, **changes}).to_json()
    write.keep(store, name, old)
    store.put(annotation_key(name), new, if_match=etag)
    return old


def test_keep_versions_and_restore_on_every_store(store: Store) -> None:
    name = good_store(store, 1)[0].name
    key = annotation_key(name)
    first = store.get(key)[0]
    _save(store, name, labeler="ana")
    second = _save(store, name, labeler="ben")
    assert [(v.revision, v.key) for v in history.versions(store, name)] == [
        (1, f"history/{name}/1.json"), (2, f"history/{name}/2.json")]
    assert store.get(f"history/{name}/1.json")[0] == first
    assert store.get(f"history/{name}/2.json")[0] == second

    done = history.restore(store, image_key(name))  # the last one replaced: ana's
    now = parse_annotation(store.get(key)[0])
    assert (done.revision, done.new_revision, now.labeler, now.revision) == (2, 4, "ana", 4)
    assert done.replaced == f"history/{name}/3.json"  # ben's, kept: the restore can be undone
    assert parse_annotation(store.get(done.replaced)[0]).labeler == "ben"
    back = history.restore(store, name)
    assert parse_annotation(store.get(key)[0]).labeler == "ben" and back.revision == 3
    history.restore(store, name, revision=1)
    assert parse_annotation(store.get(key)[0]).model_dump(exclude={"revision"}) == \
        parse_annotation(first).model_dump(exclude={"revision"})


def test_keep_never_overwrites_a_different_version_of_one_revision(local_store: LocalStore) -> None:
    name = "a.jpg"
    k1 = write.keep(local_store, name, b'{"revision": 3, "labeler": "ana"}')
    k2 = write.keep(local_store, name, b'{"revision": 3, "labeler": "ben"}')
    again = write.keep(local_store, name, b'{"revision": 3, "labeler": "ana"}')
    assert k1 == again == "history/a.jpg/3.json" and k2.startswith("history/a.jpg/3.")
    assert k1 != k2 and local_store.get(k2)[0] == b'{"revision": 3, "labeler": "ben"}'
    assert len(history.versions(local_store, name)) == 2


def test_restore_is_conditional_on_what_it_read(local_store: LocalStore) -> None:
    name = good_store(local_store, 1)[0].name
    _save(local_store, name, labeler="ana")
    real_put = local_store.put

    def racing_put(key: str, data: bytes, **kw: object) -> str:
        if key == annotation_key(name) and kw.get("if_match"):
            real_put(key, b"a labeler's save that landed meanwhile")
        return real_put(key, data, **kw)  # type: ignore[arg-type]

    local_store.put = racing_put  # type: ignore[method-assign]
    with pytest.raises(Conflict, match="changed while restoring"):
        history.restore(local_store, name)
    assert local_store.get(annotation_key(name))[0] == b"a labeler's save that landed meanwhile"


@pytest.fixture
def app_store(local_store: LocalStore) -> LocalStore:
    good_store(local_store, 2)
    return local_store


def test_every_save_of_the_app_keeps_the_version_it_replaces(app_store: LocalStore) -> None:
    app = make_app(app_store)
    name = sorted(k.split("/", 1)[1] for k in app_store.list("cone_img/"))[0]
    ana = Labeler(app, "ana")
    r = ana.c.get(f"/api/annotations/cone_img/{name}")
    before = app_store.get(annotation_key(name))[0]
    body = {k: r.json[k] for k in ("status", "keypoints", "visibility", "color")}
    body["keypoints"][0] = [body["keypoints"][0][0] + 1.0, body["keypoints"][0][1]]
    saved = ana.put(f"cone_img/{name}", body, **{"If-Match": r.headers["ETag"]})
    assert saved.status_code == 200, saved.json
    kept = history.versions(app_store, name)
    assert [v.revision for v in kept] == [1]
    assert app_store.get(kept[0].key)[0] == before
    # A save that loses its condition replaced nothing, and nothing new is kept for it.
    stale = ana.put(f"cone_img/{name}", body, **{"If-Match": r.headers["ETag"]})
    assert stale.status_code == 412 and len(history.versions(app_store, name)) == 1


def test_restore_cli_puts_back_and_refuses_clearly(tmp_path: Path) -> None:
    store = LocalStore(tmp_path / "s")
    name = good_store(store, 1)[0].name
    _save(store, name, labeler="ana")
    runner = CliRunner()
    res = runner.invoke(main, ["restore", "--store", str(tmp_path / "s"), f"cone_img/{name}",
                               "--revision", "1"])
    assert res.exit_code == 0, res.output
    assert f"restored annotations/{name}.json to revision 1 (saved as revision 3)" in res.output
    assert parse_annotation(store.get(annotation_key(name))[0]).labeler == "tester"
    for args, words in ([name, "--revision", "9"], "no revision 9"), (["b.jpg"], "no kept versions"):
        res = runner.invoke(main, ["restore", "--store", str(tmp_path / "s"), *args])
        assert res.exit_code == 2 and words in res.output, res.output
        assert "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1


def test_copy_carries_history_and_keeps_what_it_replaces(tmp_path: Path) -> None:
    src, dst = LocalStore(tmp_path / "a"), LocalStore(tmp_path / "b")
    name = good_store(src, 2)[0].name
    copy(src, dst)
    old_dst = dst.get(annotation_key(name))[0]
    _save(src, name, labeler="ana")  # newer in the source: the copy replaces dst's
    res = copy(src, dst)
    # The history entry is copied, or was already written by the copy's keep: either way equal.
    assert not res.failed and not res.kept
    assert dst.get(annotation_key(name))[0] == src.get(annotation_key(name))[0]
    assert dst.get(f"history/{name}/1.json")[0] == old_dst == src.get(f"history/{name}/1.json")[0]
    dst.put(f"history/{name}/1.json", b"another version, kept under this key in dst")
    res = copy(src, dst)
    assert f"history/{name}/1.json" in dict(res.kept)
    assert dst.get(f"history/{name}/1.json")[0] == b"another version, kept under this key in dst"
