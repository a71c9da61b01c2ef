"""The kept versions of an annotation, under `history/<image file name>/<revision>.json`, and
`restore`, which puts one back.

They are written by the one writer (conedata.labels.write.keep), before each write that replaces
or removes `annotations/<name>.json`; see there for why a crash leaves one version too many,
never one too few, and how two files of one revision are both kept.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..layout import HISTORY, annotation_key, crop_name, history_prefix
from ..schema import SchemaError, parse_annotation
from ..storage import NotFound, Store
from . import write


class HistoryError(ValueError):
    """Nothing to restore, or no such revision: the message says which."""


@dataclass(frozen=True)
class Version:
    """One kept version: its revision and key in the store."""

    revision: int
    key: str


def versions(store: Store, image: str) -> list[Version]:
    """The kept versions of `image`, oldest revision first."""
    prefix = history_prefix(image)
    out = [v for key in store.list(prefix) if (v := _version(prefix, key))]
    return sorted(out, key=lambda v: (v.revision, v.key))


def every_version(store: Store) -> dict[str, list[Version]]:
    """The kept versions of every crop, by crop name, oldest revision first: one listing."""
    out: dict[str, list[Version]] = {}
    for key in store.list(HISTORY):
        name = key[len(HISTORY):].split("/", 1)[0]
        if (v := _version(history_prefix(name), key)) is not None:
            out.setdefault(name, []).append(v)
    return {name: sorted(vs, key=lambda v: (v.revision, v.key)) for name, vs in out.items()}


def _version(prefix: str, key: str) -> Version | None:
    head = key[len(prefix):].split(".", 1)[0]
    if key.startswith(prefix) and key.endswith(".json") and head.isdigit():
        return Version(int(head), key)
    return None


@dataclass(frozen=True)
class Restored:
    """What `restore` did."""

    image: str
    revision: int  # the kept version put back
    new_revision: int  # its revision as the current file
    replaced: str | None  # history key of the version it replaced, None if there was none

    def summary(self) -> str:
        text = (f"restored {annotation_key(self.image)} to revision {self.revision} "
                f"(saved as revision {self.new_revision})")
        if self.replaced:
            text += f"; the version it replaced is kept as {self.replaced}"
        return text


def restore(store: Store, image: str, revision: int | None = None) -> Restored:
    """Put a kept version of `image`'s annotation back (by default the last one replaced).

    The version goes back with the next revision number, so revisions only grow; the current
    file is kept first, so a restore can be undone by another. The write is conditional on the
    current file as read (Conflict if someone saves meanwhile).
    """
    name = crop_name(image)
    kept = versions(store, name)
    if not kept:
        raise HistoryError(f"no kept versions of {annotation_key(name)} under {history_prefix(name)}")
    try:
        current, etag = store.get(annotation_key(name))
    except NotFound:
        current, etag = None, None
    if revision is None:
        # The last one replaced that differs from what is there now (a save that lost its
        # condition may have kept a copy of the current file).
        pick = next((v for v in reversed(kept) if store.get(v.key)[0] != current), None)
        if pick is None:
            raise HistoryError(f"every kept version of {annotation_key(name)} is the current one")
    else:
        pick = next((v for v in reversed(kept) if v.revision == revision), None)
        if pick is None:
            have = ", ".join(str(v.revision) for v in kept)
            raise HistoryError(f"no revision {revision} of {annotation_key(name)} is kept "
                               f"(kept: {have})")
    data, _ = store.get(pick.key)
    try:
        ann = parse_annotation(data)
    except SchemaError as e:
        raise HistoryError(f"{pick.key} is not a valid annotation: {e}") from None
    new_revision = max(write.revision_of(current) if current else 0, max(v.revision for v in kept)) + 1
    restored = ann.model_copy(update={"revision": new_revision})
    try:
        before = parse_annotation(current) if current is not None else None
    except SchemaError:
        before = None
    written = write.annotation(store, name, restored, old=current, etag=etag, before=before,
                               as_kept=True, conflict=f"{annotation_key(name)} changed while restoring it; "
                               "nothing was restored (run restore again)")
    return Restored(name, pick.revision, new_revision, written.kept)
