"""Gold crops: labels known to be right, and the answers labelers give on them unannounced.

`gold/<name>.json` holds the gold label (an Annotation), written once by `conedata gold add`
from reviewer-accepted annotations or from a file (crop names whose current label is right, or
whole annotations such as the synthetic demo's exact points). The app hands gold crops to each
labeler now and then, like any crop; the labeler's save of one goes to
`gold-answers/<name>/<labeler>.json` and never touches the gold label or the crop's annotation.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from .. import layout
from ..schema import Annotation, SchemaError, parse_annotation
from ..storage import NotFound, Store
from . import write
from .refusals import Conflict
from .saving import Saved, create_labeling


class GoldError(ValueError):
    """A gold source that cannot be read: the message says which line and why."""


@dataclass
class Added:
    """What `add` did."""

    added: list[str] = field(default_factory=list)
    same: list[str] = field(default_factory=list)  # already gold with exactly this label
    kept: list[tuple[str, str]] = field(default_factory=list)  # (name, why it was left)

    def summary(self) -> str:
        text = f"{len(self.added)} gold crops added, {len(self.same)} already gold"
        if self.kept:
            text += f", {len(self.kept)} left out:\n" + "\n".join(
                f"  {name}: {why}" for name, why in self.kept[:20])
        return text


def gold_names(store: Store) -> list[str]:
    """The crop names that have a gold label."""
    return [n for k in store.list(layout.GOLD) if (n := layout.json_name(layout.GOLD, k))]


def read_gold(store: Store, name: str) -> Annotation | None:
    try:
        return parse_annotation(store.get(layout.gold_key(name))[0])
    except (NotFound, SchemaError):
        return None


def is_gold(store: Store, name: str) -> bool:
    return store.etag(layout.gold_key(name)) is not None


def read_answer(store: Store, name: str, labeler: str) -> tuple[Annotation, str] | None:
    """`labeler`'s answer on gold crop `name` and its ETag; None if she gave none."""
    try:
        data, etag = store.get(layout.gold_answer_key(name, labeler))
        ann = parse_annotation(data)
    except (NotFound, SchemaError):
        return None
    return (ann, etag) if ann.labeler == labeler else None


def _accepted(store: Store) -> Iterator[tuple[str, Annotation | str]]:
    for key in store.list(layout.ANNOTATIONS):
        name = layout.annotation_name(key)
        if name is None:
            continue
        try:
            ann = parse_annotation(store.get(key)[0])
        except (NotFound, SchemaError):
            continue
        if ann.review is not None and ann.review.state == "accepted":
            yield name, ann


def _from_file(store: Store, path: Path) -> Iterator[tuple[str, Annotation | str]]:
    """Each line: a crop name (its current label is right) or a whole annotation as JSON."""
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise GoldError(f"cannot read {path}: {e}") from None
    if not any(line.strip() for line in lines):
        raise GoldError(f"{path} lists no crops")
    for number, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("{"):
            try:
                ann = parse_annotation(line)
            except SchemaError as e:
                raise GoldError(f"{path}:{number}: {e}") from None
            if not ann.image:
                raise GoldError(f"{path}:{number}: an annotation needs its image field")
            yield layout.crop_name(ann.image), ann
            continue
        name = layout.crop_name(line)
        try:
            yield name, parse_annotation(store.get(layout.annotation_key(name))[0])
        except NotFound:
            yield name, "no annotation to take as gold"
        except SchemaError as e:
            yield name, f"its annotation is not valid ({e})"


def add(store: Store, *, from_accepted: bool = False, from_file: str | Path | None = None) -> Added:
    """Mark crops as gold; an existing different gold label is left as it is (and reported)."""
    if from_accepted == (from_file is not None):
        raise GoldError("pass exactly one of --from-accepted or --from FILE")
    source = _accepted(store) if from_accepted else _from_file(store, Path(from_file or ""))
    done = Added()
    for name, got in source:
        if isinstance(got, str):
            done.kept.append((name, got))
            continue
        if got.status != "labeled":
            done.kept.append((name, "a rejected crop has no points to be gold"))
            continue
        if store.etag(layout.image_key(name)) is None:
            done.kept.append((name, "no such crop in the store"))
            continue
        data = got.to_json()
        try:
            write.labeling(store, layout.gold_key(name), got, old=None, etag=None,
                           conflict=f"{layout.gold_key(name)} exists")
            done.added.append(name)
        except Conflict:
            if store.get(layout.gold_key(name))[0] == data:
                done.same.append(name)
            else:
                done.kept.append((name, "already gold with another label (remove gold/ first)"))
    return done


def record_answer(store: Store, name: str, body: Mapping[str, Any], *, labeler: str,
                  size: tuple[int, int], now: datetime | None = None) -> Saved:
    """Store `labeler`'s answer on gold crop `name`: one per labeler, never over the gold label."""
    return create_labeling(store, layout.gold_answer_key(name, labeler), name, body,
                           labeler=labeler, size=size, now=now,
                           taken=f"was saved by {labeler} already")


def answers(store: Store, name: str) -> dict[str, Annotation]:
    """The labelers' answers on gold crop `name`, by labeler."""
    prefix = f"{layout.GOLD_ANSWERS}{layout.crop_name(name)}/"
    out = {}
    for key in store.list(prefix):
        try:
            ann = parse_annotation(store.get(key)[0])
        except (NotFound, SchemaError):
            continue
        if ann.labeler:
            out[ann.labeler] = ann
    return out

