"""Validate a store: every annotation and image, each problem under a named reason.

The scan is the first step of `conedata build` and the whole of `conedata validate`; the
reasons, their severities and the report are `conedata.problems`'.
"""

from __future__ import annotations

import functools
import hashlib
import multiprocessing
import os
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import ValidationError

from conedata import geometry, images, layout
from conedata.bounded_json import load_json
from conedata.images import MAX_BYTES, MIN_SIDE
from conedata.ledger import Ledger
from conedata.pool import THREADS, bounded_map
from conedata.problems import Problem, report
from conedata.schema import Annotation, bounds_problems, format_errors, parse_crop_info
from conedata.split import SPLITS
from conedata.storage import LocalStore, Store, StoreError

_SCHEMA_REASONS = {
    "keypoints_count": "keypoint_count",
    "keypoint_finite": "keypoint_not_finite",
    "keypoint_bounds": "keypoint_outside_image",
    "keypoint_range": "keypoint_outside_image",
    "visibility_count": "bad_visibility",
    "visibility_value": "bad_visibility",
    "visibility_missing": "bad_visibility",
}


@dataclass(frozen=True, slots=True)
class Crop:
    """A labelled crop whose annotation passed the schema; small and picklable."""

    name: str
    source: str | None
    color: str | None
    labeler: str | None
    keypoints: tuple[tuple[float, float], ...]
    visibility: tuple[int, ...]
    width: int | None
    height: int | None
    annotation_sha256: str
    review: str | None = None  # the review state of this version: accepted, returned or none

    @property
    def image_key(self) -> str:
        return layout.image_key(self.name)

    @property
    def annotation_key(self) -> str:
        return layout.annotation_key(self.name)


@dataclass
class Scan:
    """The annotation pass: usable crops, problems so far, and everything counted."""

    crops: list[Crop] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    images: dict[str, int | None] = field(default_factory=dict)  # name -> size in bytes, if listed
    annotations: int = 0
    statuses: Counter[str] = field(default_factory=Counter)
    unlabelled: list[str] = field(default_factory=list)
    crop_meta: set[str] = field(default_factory=set)  # names with crops/<name>.json


def fetch(store: Store, key: str, limit: int | None = None) -> bytes | Exception:
    """The object's bytes, or the exception that says why not (never raised: one unreadable
    object is that crop's problem, not the run's); TooLarge over `limit` bytes."""
    try:
        return store.read(key, limit=limit)
    except StoreError as e:  # one unreadable object is that crop's problem, not the run's
        return e


# JSON's names for what a JSON text that is not an object holds (not Python's "list", "str").
_JSON_TYPES = {list: "array", str: "string", int: "number", float: "number", bool: "boolean",
               type(None): "null"}


def parse(key: str, data: bytes) -> Annotation | Problem:
    """The annotation, or the problem that names why it is not one."""
    try:  # pydantic's own JSON parser is a quarter cheaper; a refusal is retold below
        return Annotation.model_validate_json(data)
    except (ValidationError, OverflowError):  # OverflowError: an integer no float can hold
        pass
    try:
        raw = load_json(data)
    except (ValueError, UnicodeDecodeError) as e:
        return Problem("invalid_json", key, f"not valid JSON: {e}")
    if not isinstance(raw, dict):
        return Problem("invalid_json", key, f"a JSON {_JSON_TYPES.get(type(raw), 'value')}, "
                       "not an object")
    try:
        return Annotation.model_validate(raw)
    except ValidationError as e:
        types = [err["type"] for err in e.errors(include_url=False)]
        reason = next((_SCHEMA_REASONS[t] for t in types if t in _SCHEMA_REASONS), "schema_error")
        return Problem(reason, key, "; ".join(format_errors(e)))


@dataclass
class Listing:
    """What listing alone tells: images and their sizes, annotated names, name-level problems."""

    images: dict[str, int | None] = field(default_factory=dict)  # name -> size in bytes, if listed
    annotated: list[str] = field(default_factory=list)  # names with annotations/<name>.json
    collisions: dict[str, str] = field(default_factory=dict)  # name -> the name it collides with
    crop_meta: set[str] = field(default_factory=set)  # names with crops/<name>.json (conedata crop)
    unlabelled: list[str] = field(default_factory=list)  # images without an annotation, in order
    problems: list[Problem] = field(default_factory=list)


def listing(store: Store) -> Listing:
    """List cone_img/ and annotations/ (no object is read), held in memory."""
    ledger = Ledger()
    try:
        ledger.fill(store)
        out = Listing(images=dict(ledger.images()), crop_meta=set(ledger.metas()),
                      unlabelled=list(ledger.unlabelled()),
                      problems=[Problem(*row) for row in ledger.problems()])
        for crop in ledger.annotated():
            out.annotated.append(crop.name)
            if crop.collides_with:
                out.collisions[crop.name] = crop.collides_with
    finally:
        ledger.close()
    return out


def read_crop(name: str, data: bytes | Exception, images: dict[str, int | None] | set[str],
              collisions: dict[str, str]) -> tuple[str | None, Crop | Problem]:
    """(status, crop or the problem that keeps it out) for annotations/<name>.json."""
    key = layout.annotation_key(name)
    if isinstance(data, Exception):
        return None, Problem("unreadable", key, str(data))
    ann = parse(key, data)
    if isinstance(ann, Problem):
        return None, ann
    if ann.status == "rejected":
        return "rejected", Problem(f"rejected:{ann.reject_reason}", key, ann.reject_reason or "")
    if name not in images:
        return ann.status, Problem("missing_image", key, f"no {layout.image_key(name)} in the store")
    if name in collisions:
        return ann.status, Problem("name_collision", key,
                                   f"{name} and {collisions[name]} would share release names")
    return ann.status, Crop(
        name=name,
        source=ann.source,
        color=ann.color,
        labeler=ann.labeler,
        keypoints=tuple((float(x), float(y)) for x, y in ann.keypoints or ()),
        visibility=tuple(int(v) for v in ann.visibility or ()),
        width=ann.width,
        height=ann.height,
        annotation_sha256=hashlib.sha256(data).hexdigest(),
        review=ann.review.state if ann.review is not None else None,
    )


def scan(store: Store, *, threads: int = THREADS, progress: Callable[[int], None] | None = None) -> Scan:
    """List the store and read every annotation (concurrently); no image is read yet."""
    lst = listing(store)
    out = Scan(images=lst.images, problems=list(lst.problems), annotations=len(lst.annotated))
    out.unlabelled = lst.unlabelled
    out.crop_meta = lst.crop_meta
    keys = [layout.annotation_key(n) for n in lst.annotated]
    for name, data in zip(lst.annotated, bounded_map(lambda k: fetch(store, k), keys, threads),
                          strict=True):
        if progress:
            progress(1)
        status, item = read_crop(name, data, lst.images, lst.collisions)
        if status:
            out.statuses[status] += 1
        if isinstance(item, Problem):
            out.problems.append(item)
        else:
            out.crops.append(item)
    return out


def sourceless(store: Store, result: Scan, threads: int = THREADS) -> list[Problem]:
    """`no_source` for each labelled crop whose frame neither its annotation nor its `crops/`
    record names, when other crops' do: the build splits such a crop on its own, so it may
    land in another split than its frame-mates (a store where no crop has one is split per
    crop throughout, and says nothing)."""
    missing = [c for c in result.crops if not c.source]
    if not missing:
        return []
    recorded = [c for c in missing if c.name in result.crop_meta]
    infos = bounded_map(lambda c: fetch(store, layout.crop_info_key(c.name)), recorded, threads)
    framed = {c.name for c, data in zip(recorded, infos, strict=True)
              if (info := parse_crop_info(data if isinstance(data, bytes) else None)) and info.source}
    without = [c for c in missing if c.name not in framed]
    have = len(result.crops) - len(without)
    if not without or not have:
        return []
    return [Problem("no_source", c.annotation_key,
                    f"no source frame in its annotation or {layout.crop_info_key(c.name)}: "
                    f"split on its own ({have} of {len(result.crops)} labelled crops have one)")
            for c in without]


def decode(key: str, data: bytes) -> np.ndarray | Problem:
    """Decode `key`'s bytes to a BGR uint8 array, or the problem that says why not."""
    try:
        return images.decode(data)
    except images.BadImage as e:
        return Problem(e.reason, key, str(e))


def check_crop(crop: Crop, width: int, height: int,
               rotation: int = 0) -> tuple[list[Problem], list[Problem]]:
    """(errors, warnings) of a labelled crop against its real image size; `rotation`: it is
    an upright crop turned that far clockwise (geometry.check)."""
    key = crop.annotation_key
    if min(width, height) < MIN_SIDE:
        return [Problem("too_small", crop.image_key, f"{width}x{height} px")], []
    if crop.width is not None and crop.height is not None and (crop.width, crop.height) != (width, height):
        return [Problem("size_mismatch", key,
                        f"annotation says {crop.width}x{crop.height}, image is {width}x{height}")], []
    outside = bounds_problems(list(crop.keypoints), list(crop.visibility), width, height)
    if outside:
        return [Problem("keypoint_outside_image", key, "; ".join(outside))], []
    warnings = [
        Problem(f"geometry:{w.code}", key, w.message)
        for w in geometry.check(list(crop.keypoints), list(crop.visibility), width, height,
                                crop.color, rotation)
    ]
    return [], warnings


class Duplicates:
    """Remembers image digests in the order crops are seen; the first name keeps the bytes."""

    def __init__(self, ledger: Ledger | None = None) -> None:
        self.first: dict[str | bytes, str] = {}
        self.ledger = ledger  # kept there instead of in memory

    def see(self, name: str, digest: str | bytes) -> Problem | None:
        return self.see_all([(name, digest)])[0]

    def see_all(self, crops: Sequence[tuple[str, str | bytes]]) -> list[Problem | None]:
        """For each (name, digest) in order: the duplicate problem, or None for the first."""
        if self.ledger is not None:
            kept = self.ledger.first_with([(d, n) for n, d in crops])
        else:
            kept = [self.first.setdefault(d, n) for n, d in crops]
        return [None if k == n else
                Problem("duplicate_image", layout.image_key(n), f"same bytes as {layout.image_key(k)}")
                for (n, _), k in zip(crops, kept, strict=True)]


def _image_check(store: Store, name: str) -> tuple[str, str | None, tuple[int, int] | None, Problem | None]:
    key = layout.image_key(name)
    data = fetch(store, key)
    if isinstance(data, Exception):
        return name, None, None, Problem("unreadable", key, str(data))
    digest = hashlib.sha256(data).hexdigest()
    img = decode(key, data)
    if isinstance(img, Problem):
        return name, digest, None, img
    return name, digest, (img.shape[1], img.shape[0]), None


def _image_chunk(store: Store, names: list[str]) -> list[tuple[str, str | None, tuple[int, int] | None, Problem | None]]:
    return [_image_check(store, n) for n in names]


def _image_checks(store: Store, names: list[str], threads: int) -> Iterator[
        tuple[str, str | None, tuple[int, int] | None, Problem | None]]:
    """`_image_check` of each name, in order: on every core for a folder (decoding is CPU work
    that threads share under the GIL), on threads for S3 (network waits)."""
    workers = os.cpu_count() or 1
    if not isinstance(store, LocalStore) or workers < 2 or len(names) < 1000:
        yield from bounded_map(lambda n: _image_check(store, n), names, threads)
        return
    chunks = (names[i:i + 256] for i in range(0, len(names), 256))
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
        for part in bounded_map(functools.partial(_image_chunk, store), chunks,
                                window=2 * workers, pool=pool):
            yield from part


def release_rotations(store: Store) -> dict[str, int]:
    """How far each turned image of a release's legacy/ folder is rotated clockwise, from the
    release's native rows; {} for any other store (its crops are upright)."""
    if not (isinstance(store, LocalStore) and store.root.name == "legacy"
            and (store.root.parent / "manifest.json").is_file()):
        return {}
    from conedata import dataset

    return {row["image"].rsplit("/", 1)[-1]: int(row["rotation"])
            for split in SPLITS for row in dataset.rows(store.root.parent, split).values()
            if row.get("rotation")}


def validate(store: Store, *, threads: int = THREADS, progress: bool = False) -> dict[str, Any]:
    """Read every annotation and every image; the full report as a JSON-able dict. A release's
    legacy/ folder is checked as its native rows say it was turned (release_rotations)."""
    from tqdm import tqdm

    bar = tqdm(desc="annotations", unit="file", disable=not progress, leave=False)
    result = scan(store, threads=threads, progress=bar.update)
    bar.close()
    problems = list(result.problems)
    # Said only of a crop a release would take: one with errors is left out anyway.
    no_source = {layout.annotation_name(p.key): p for p in sourceless(store, result, threads)}
    crops = {c.name: c for c in result.crops}
    turned = release_rotations(store)
    dups = Duplicates()
    too_big = {n for n, size in result.images.items() if size is not None and size > MAX_BYTES}
    problems += [Problem("image_too_large", layout.image_key(n), f"{result.images[n]} bytes")
                 for n in sorted(too_big)]
    names = [n for n in result.images if n not in too_big]
    usable = warned = 0
    for name, digest, size, problem in tqdm(_image_checks(store, names, threads), total=len(names),
                                            desc="images", unit="img", disable=not progress,
                                            leave=False):
        found = [problem] if problem else []
        dup = dups.see(name, digest) if digest else None
        if dup and not problem:
            found.append(dup)
        crop = crops.get(name)
        if crop is not None and not found and size is not None:
            errors, warnings = check_crop(crop, size[0], size[1], turned.get(name, 0))
            found += errors + warnings
            if not errors:
                usable += 1
                warned += bool(warnings)
                found += [no_source[name]] if name in no_source else []
        problems += found
    return report(store.url, problems, {
        "images": len(result.images),
        "annotations": result.annotations,
        "labeled": result.statuses["labeled"],
        "rejected": result.statuses["rejected"],
        "unlabelled": len(result.unlabelled),
        "usable": usable,
        "usable_with_warnings": warned,
    })
