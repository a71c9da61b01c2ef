"""Validate a store: every annotation and image, each problem under a named reason.

Reasons have a severity: `error` (the crop cannot go into a release), `warning` (implausible
geometry: kept unless the build says `--drop warnings`) and `info` (rejected or unlabelled crops,
left out by design). The scan is the first step of `conedata build` and the whole of
`conedata validate`; its report is machine-readable JSON in the manner of Datumaro's `validate`.
"""

from __future__ import annotations

import functools
import hashlib
import json
import multiprocessing
import os
import struct
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import IO, Any, TypeVar

import cv2
import numpy as np
from pydantic import ValidationError

from conedata import geometry, layout
from conedata.ledger import Ledger
from conedata.schema import Annotation, bounds_problems, format_errors, load_json
from conedata.storage import LocalStore, Store

MIN_SIDE = 10  # Ultralytics and RektNet both drop crops under 10 px (toolkit-anchors.md §0)
MAX_SIDE = 4096  # crops are 20-300 px; a bigger "crop" is a frame or a decompression bomb
MAX_BYTES = 20 * 1024 * 1024
EXAMPLES = 5
THREADS = 32

REASONS: dict[str, tuple[str, str]] = {
    "invalid_json": ("error", "annotation file is not valid JSON"),
    "keypoint_count": ("error", "annotation does not hold exactly six keypoints"),
    "keypoint_not_finite": ("error", "a keypoint coordinate is NaN or infinite"),
    "keypoint_outside_image": ("error", "a keypoint lies outside the image"),
    "bad_visibility": ("error", "visibility missing or not 0/1/2 for each point"),
    "schema_error": ("error", "annotation does not follow the schema"),
    "missing_image": ("error", "annotation without an image"),
    "unreadable": ("error", "the store could not return the object"),
    "undecodable_image": ("error", "image bytes do not decode (truncated, not an image)"),
    "image_too_large": ("error", f"image over {MAX_SIDE} px a side or {MAX_BYTES >> 20} MB"),
    "size_mismatch": ("error", "image size differs from the annotation's width/height"),
    "too_small": ("error", f"crop under {MIN_SIDE} px a side"),
    "duplicate_image": ("error", "the same image bytes under another name (kept: the first)"),
    "name_collision": ("error", "two crops with the same name stem (kept: the first)"),
    "stray_file": ("warning", "a file under annotations/ that is not <image>.json"),
    "unlabelled": ("info", "image without annotation"),
}
_SCHEMA_REASONS = {
    "keypoints_count": "keypoint_count",
    "keypoint_finite": "keypoint_not_finite",
    "keypoint_bounds": "keypoint_outside_image",
    "visibility_count": "bad_visibility",
    "visibility_value": "bad_visibility",
    "visibility_missing": "bad_visibility",
}


def reason_info(reason: str) -> tuple[str, str]:
    """(severity, description) of a reason, including `rejected:<why>` and `geometry:<code>`."""
    if reason.startswith("rejected:"):
        return "info", f"rejected by a labeler as {reason.split(':', 1)[1]}"
    if reason.startswith("geometry:"):
        return "warning", f"implausible cone geometry ({reason.split(':', 1)[1]})"
    return REASONS[reason]


@dataclass(frozen=True, slots=True)
class Problem:
    """One finding: which reason, which object, what exactly."""

    reason: str
    key: str
    message: str

    @property
    def severity(self) -> str:
        return reason_info(self.reason)[0]

    def to_dict(self) -> dict[str, str]:
        return {"reason": self.reason, "severity": self.severity, "key": self.key,
                "message": self.message}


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
    images: dict[str, int] = field(default_factory=dict)  # name -> size in bytes
    annotations: int = 0
    statuses: Counter[str] = field(default_factory=Counter)
    unlabelled: list[str] = field(default_factory=list)


T = TypeVar("T")
R = TypeVar("R")


def bounded_map(
    fn: Callable[[T], R], items: Iterable[T], threads: int = THREADS, window: int = 0,
    pool: Executor | None = None,
) -> Iterator[R]:
    """`map(fn, items)` on a thread pool (or the `pool` passed), in order, with at most `window`
    results held. A `pool` passed in is used and left running (its threads keep their store
    connections)."""
    window = window or threads * 4
    if pool is None:
        with ThreadPoolExecutor(threads) as own:
            yield from bounded_map(fn, items, threads, window, own)
        return
    pending: deque[Future[R]] = deque()
    for item in items:
        pending.append(pool.submit(fn, item))
        if len(pending) >= window:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()


def fetch(store: Store, key: str, limit: int | None = None) -> bytes | Exception:
    """The object's bytes, or the exception that says why not (never raised: one unreadable
    object is that crop's problem, not the run's); TooLarge over `limit` bytes."""
    try:
        return store.read(key, limit=limit)
    except Exception as e:  # every store failure is this crop's problem, not the build's
        return e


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
        return Problem("invalid_json", key, f"a JSON {type(raw).__name__}, not an object")
    try:
        return Annotation.model_validate(raw)
    except ValidationError as e:
        types = [err["type"] for err in e.errors(include_url=False)]
        reason = next((_SCHEMA_REASONS[t] for t in types if t in _SCHEMA_REASONS), "schema_error")
        return Problem(reason, key, "; ".join(format_errors(e)))


@dataclass
class Listing:
    """What listing alone tells: images and their sizes, annotated names, name-level problems."""

    images: dict[str, int] = field(default_factory=dict)  # name -> size in bytes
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


def read_crop(name: str, data: bytes | Exception, images: dict[str, int] | set[str],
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
    )


def scan(store: Store, *, threads: int = THREADS, progress: Callable[[int], None] | None = None) -> Scan:
    """List the store and read every annotation (concurrently); no image is read yet."""
    lst = listing(store)
    out = Scan(images=lst.images, problems=list(lst.problems), annotations=len(lst.annotated))
    out.unlabelled = lst.unlabelled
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


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG or PNG header without decoding; None if not found."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        return struct.unpack(">II", data[16:24])
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        length = struct.unpack(">H", data[i + 2:i + 4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return w, h
        i += 2 + length
    return None


def _complete(data: bytes) -> bool:
    """A JPEG ends with EOI and a PNG with IEND; libjpeg would silently grey-fill the rest."""
    tail = data.rstrip(b"\x00")
    if data[:2] == b"\xff\xd8":
        return tail.endswith(b"\xff\xd9")
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return b"IEND" in tail[-12:]
    return True


def decode(key: str, data: bytes) -> np.ndarray | Problem:
    """Decode to a BGR uint8 array, refusing truncated, non-image and oversized bytes."""
    if len(data) > MAX_BYTES:
        return Problem("image_too_large", key, f"{len(data)} bytes")
    size = image_size(data)
    if size and max(size) > MAX_SIDE:
        return Problem("image_too_large", key, f"{size[0]}x{size[1]} px")
    if not _complete(data):
        return Problem("undecodable_image", key, "truncated: the file ends before the image does")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        head = data[:16]
        return Problem("undecodable_image", key, f"not a decodable image (starts {head!r})")
    if max(img.shape[:2]) > MAX_SIDE:
        return Problem("image_too_large", key, f"{img.shape[1]}x{img.shape[0]} px")
    return img


def check_crop(crop: Crop, width: int, height: int) -> tuple[list[Problem], list[Problem]]:
    """(errors, warnings) of a labelled crop against its real image size."""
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
        for w in geometry.check(list(crop.keypoints), list(crop.visibility), width, height, crop.color)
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
    """`_image_check` of each name, in order: on every core for a folder (decoding is CPU
    work: threads kept 1.5 of 2 cores busy [measured]), on threads for S3 (network waits)."""
    workers = os.cpu_count() or 1
    if not isinstance(store, LocalStore) or workers < 2 or len(names) < 1000:
        yield from bounded_map(lambda n: _image_check(store, n), names, threads)
        return
    chunks = (names[i:i + 256] for i in range(0, len(names), 256))
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
        for part in bounded_map(functools.partial(_image_chunk, store), chunks,
                                window=2 * workers, pool=pool):
            yield from part


def validate(store: Store, *, threads: int = THREADS, progress: bool = False) -> dict[str, Any]:
    """Read every annotation and every image; the full report as a JSON-able dict."""
    from tqdm import tqdm

    bar = tqdm(desc="annotations", unit="file", disable=not progress, leave=False)
    result = scan(store, threads=threads, progress=bar.update)
    bar.close()
    problems = list(result.problems)
    crops = {c.name: c for c in result.crops}
    dups = Duplicates()
    too_big = {n for n, size in result.images.items() if size > MAX_BYTES}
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
            errors, warnings = check_crop(crop, *size)
            found += errors + warnings
            if not errors:
                usable += 1
                warned += bool(warnings)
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


def report(store_url: str, problems: list[Problem], counts: dict[str, int]) -> dict[str, Any]:
    """The JSON report: counts, one entry per reason (count + examples), every problem."""
    problems = sorted(problems, key=lambda p: (p.key, p.reason))
    rep = summary(store_url, problems, counts)
    rep["problems"] = [p.to_dict() for p in problems]
    return rep


def summary(store_url: str, problems: Iterable[Problem], counts: dict[str, int]) -> dict[str, Any]:
    """The report without its list of every problem, from problems sorted by key and reason
    (one pass, memory bounded by the number of reasons)."""
    by_reason: dict[str, dict[str, Any]] = {}
    severities: Counter[str] = Counter()
    for p in problems:
        got = by_reason.setdefault(p.reason, {"count": 0, "examples": []})
        got["count"] += 1
        if len(got["examples"]) < EXAMPLES:
            got["examples"].append({"key": p.key, "message": p.message})
        severities[p.severity] += 1
    order = {"error": 0, "warning": 1, "info": 2}
    reasons = {}
    for reason in sorted(by_reason, key=lambda r: (order[reason_info(r)[0]], r)):
        severity, description = reason_info(reason)
        reasons[reason] = {"severity": severity, "description": description, **by_reason[reason]}
    return {
        "store": store_url,
        "counts": counts,
        "errors": severities["error"],
        "warnings": severities["warning"],
        "reasons": reasons,
    }


def write_report(fp: IO[str], rep: dict[str, Any], problems: Iterable[Problem]) -> None:
    """`json.dump({**rep, "problems": [...]}, fp, indent=1)`, the problems streamed one by one
    (sorted as for `summary`): a store of a million unlabelled crops is a million problems.
    Each problem's text values are encoded by json's C encoder; `indent` would use its Python
    one, five times slower [measured]."""
    head = json.dumps({**rep, "problems": []}, indent=1)
    fp.write(head.removesuffix("]\n}"))
    sep = "\n"
    for p in problems:
        fields = ",\n".join([f"   {json.dumps(k)}: {json.dumps(v)}" for k, v in p.to_dict().items()])
        fp.write(f"{sep}  {{\n{fields}\n  }}")
        sep = ",\n"
    fp.write("]\n}" if sep == "\n" else "\n ]\n}")


def format_table(rep: dict[str, Any], width: int | None = None) -> str:
    """The report as a plain-text table for the terminal."""
    import shutil

    width = width or max(100, shutil.get_terminal_size((120, 24)).columns)
    lines = [f"store {rep['store']}"]
    lines.append("  " + "  ".join(f"{k} {v}" for k, v in rep["counts"].items()))
    if not rep["reasons"]:
        lines.append("no problems found")
        return "\n".join(lines)
    lines.append(f"{'severity':<8} {'reason':<28} {'count':>6}  example")
    for reason, info in rep["reasons"].items():
        ex = info["examples"][0]
        text = f"{ex['key']}: {ex['message']}"
        room = max(20, width - 46)
        if len(text) > room:
            text = text[: room - 1] + "…"
        lines.append(f"{info['severity']:<8} {reason:<28} {info['count']:>6}  {text}")
    lines.append(f"{rep['errors']} errors, {rep['warnings']} warnings")
    return "\n".join(lines)

