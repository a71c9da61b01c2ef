"""`conedata build`: filter -> split -> augment -> export, streaming, on every core.

The release is a pure function of (store contents, config). Crops are processed in chunks of a
fixed size in name order; worker processes fetch, decode, transform, encode and write the images
of a chunk, and the main process consumes the chunks strictly in order, so the bytes do not
depend on the number of workers. Randomness (boundary crops) is seeded per crop from the salt and
the crop name. The build happens in `<out>.partial` and is renamed into place only when done.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import functools
import gc
import glob
import hashlib
import itertools
import json
import multiprocessing
import os
import platform
import random
import re
import shutil
import signal
import struct
import sys
import tempfile
import zipfile
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
from pydantic import TypeAdapter, ValidationError

from conedata import __version__, augment, export, filters, layout, synth
from conedata.filters import Crop, Problem
from conedata.ledger import Annotated, Ledger, ListingChild, scratch_folder
from conedata.ledger import stem as name_stem
from conedata.schema import (
    CONE_COLORS,
    KEYPOINT_COLORS,
    SCHEMA_VERSION,
    TEMPLATE,
    CropInfo,
    parse_crop_info,
)
from conedata.split import DEFAULT_SALT, SPLITS, bucket, group_of, split_of_bucket
from conedata.storage import LocalStore, S3Store, Store, TooLarge, s3_client, write_all

SEGMENTS = ".segments"  # in <out>.partial: the stream bytes of the chunks in flight
MANIFEST_STAGE = ".manifest-files"  # manifest.json entries of the workers' files, staged
STAGE_MARK = ".conedata-stage"  # in <out>.partial while a build fills it: only such is deleted
INPUTS = "inputs.csv"
CHUNK = 128  # crops per task: part of the release order, so never derived from --workers
KAGGLE_LICENSES = ("CC0-1.0", "CC-BY-4.0", "CC-BY-SA-4.0", "CC-BY-NC-SA-4.0", "ODbL-1.0",
                   "apache-2.0", "GPL-3.0", "copyright-authors", "other", "unknown")


MIN_SIZE = 16  # the smallest side a keypoint model can use; 0 keeps each crop's own size
PLACEHOLDER_KAGGLE_ID = "your-kaggle-user/cone-keypoints"
# Kaggle's client refuses slugs outside 6-50 characters; its site takes a-z, 0-9 and '-'.
KAGGLE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*/[a-z0-9][a-z0-9-]{5,49}")


class BuildError(ValueError):
    """A build that cannot start: bad settings or an output folder in the way."""


@dataclass(frozen=True)
class BuildConfig:
    """Every setting that shapes the release (written into the manifest)."""

    size: int = 80
    rotations: tuple[int, ...] = (0, 90, 180, 270)
    augment_splits: tuple[str, ...] = ("train",)
    crop_jitter: float = 0.0
    crop_variants: int = 0
    mirror: bool = False
    split: tuple[int, ...] = (70, 20, 10)
    salt: str = DEFAULT_SALT
    keypoints: str = "all"
    drop: str = "errors"
    formats: tuple[str, ...] = export.FORMATS
    quality: int = 95
    kaggle_id: str = PLACEHOLDER_KAGGLE_ID
    license: str = "CC-BY-4.0"
    title: str = "Cone keypoints (Formula Student)"
    archive: str | None = None

    @classmethod
    def load(cls, path: str | os.PathLike[str] | None, **overrides: Any) -> BuildConfig:
        """Defaults, then a JSON or TOML file, then the non-None overrides (CLI flags), each
        checked by the one pydantic model of the settings: a bad one is one BuildError line."""
        values: dict[str, Any] = {}
        if path:
            values = _read_settings(Path(path))
        values.update({k: v for k, v in overrides.items() if v is not None})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise BuildError(f"unknown build settings: {', '.join(unknown)}")
        return cls()._with(values)

    def _with(self, values: dict[str, Any]) -> BuildConfig:
        merged = asdict(self) | {k: _LISTS.get(k, _same)(v) for k, v in values.items()}
        try:
            cfg = _settings().validate_python(merged)
        except ValidationError as e:
            raise BuildError(_one_line(e)) from None
        cfg.check()
        return cfg

    def check(self) -> None:
        """Raise BuildError naming the first bad setting."""
        for name in ("rotations", "augment_splits", "formats"):
            values = getattr(self, name)
            twice = sorted({str(v) for v in values if values.count(v) > 1})
            if twice:
                raise BuildError(f"--{name.replace('_', '-')} names {', '.join(twice)} more than "
                                 "once: each value may appear once")
        bad = [r for r in self.rotations if r not in augment.ROTATIONS]
        if bad or not self.rotations:
            raise BuildError(f"--rotations takes values from 0,90,180,270, got {self.rotations}")
        if not set(self.augment_splits) <= set(SPLITS):
            raise BuildError(f"--augment-splits takes train,val,test, got {self.augment_splits}")
        if not self.formats or not set(self.formats) <= set(export.FORMATS):
            raise BuildError(f"--formats takes {','.join(export.FORMATS)}, got {self.formats}")
        if len(self.split) != 3 or any(p < 0 for p in self.split) or sum(self.split) != 100:
            raise BuildError("--split must be three percentages train,val,test summing to 100, "
                             f"got {','.join(str(p) for p in self.split)}")
        if not (self.size == 0 or MIN_SIZE <= self.size <= 4096):
            raise BuildError(f"--size must be 0 (native) or a side of {MIN_SIZE}-4096 px, got "
                             f"{self.size}")
        if "npz" in self.formats and not self.size:
            raise BuildError("npz needs one image size: give --size, or drop npz from --formats")
        if self.keypoints not in ("all", "stripe"):
            raise BuildError(f"--keypoints is all or stripe, got {self.keypoints!r}")
        if self.keypoints == "stripe" and "legacy" in self.formats:
            raise BuildError("legacy needs --keypoints all: the authors' loader expects six points")
        if self.drop not in ("errors", "warnings"):
            raise BuildError(f"--drop is errors or warnings, got {self.drop!r}")
        if not 0 <= self.crop_jitter < 0.5:
            raise BuildError(f"--crop-jitter is a fraction in [0, 0.5), got {self.crop_jitter}")
        if not 0 <= self.crop_variants <= 20:
            raise BuildError(f"--crop-variants is 0-20, got {self.crop_variants}")
        if self.crop_variants and not self.crop_jitter:
            raise BuildError("--crop-variants needs a --crop-jitter above 0")
        if not 1 <= self.quality <= 100:
            raise BuildError(f"--quality is 1-100, got {self.quality}")
        if not KAGGLE_ID.fullmatch(self.kaggle_id):
            raise BuildError("--kaggle-id must be OWNER/SLUG, the slug 6-50 characters of "
                             f"a-z, 0-9 and '-' (Kaggle's rule), got {self.kaggle_id!r}")
        if self.license not in KAGGLE_LICENSES:
            raise BuildError(f"--license must be one of {', '.join(KAGGLE_LICENSES)}")
        if not 6 <= len(self.title) <= 50:
            raise BuildError("the title must be 6-50 characters (Kaggle)")
        if self.archive not in (None, "zip"):
            raise BuildError(f"--archive is zip, got {self.archive!r}")
        if self.archive and self.kaggle_id == PLACEHOLDER_KAGGLE_ID:
            raise BuildError("--archive packs the release for Kaggle: give --kaggle-id "
                             "OWNER/SLUG (the default is a placeholder that cannot upload)")

    @property
    def placeholder_id(self) -> bool:
        """Whether dataset-metadata.json carries the default id, which must be set to upload."""
        return self.kaggle_id == PLACEHOLDER_KAGGLE_ID

    def views(self, split: str) -> list[tuple[int, bool, int]]:
        """(variant, mirrored, rotation) of every output a crop of this split gets."""
        if split not in self.augment_splits:
            return [(0, False, 0)]
        variants = range(self.crop_variants + 1)
        mirrors = (False, True) if self.mirror else (False,)
        return [(v, m, r) for v in variants for m in mirrors for r in self.rotations]

    def command(self) -> str:
        """The `conedata build` line that rebuilds this release."""
        d = BuildConfig()
        parts = ["conedata build --store STORE --out DIR"]
        for f in fields(self):
            v = getattr(self, f.name)
            if v == getattr(d, f.name) and f.name not in ("size", "rotations", "split", "salt"):
                continue
            flag = "--" + f.name.replace("_", "-")
            if isinstance(v, bool):
                parts.append(flag) if v else None
            elif isinstance(v, tuple):
                parts.append(f"{flag} {','.join(str(x) for x in v)}")
            elif v is not None:
                parts.append(f"{flag} {v}")
        return " ".join(parts)


def _read_settings(path: Path) -> dict[str, Any]:
    """The settings of a JSON or TOML file, names as flags or as fields."""
    text = path.read_bytes()
    try:
        if path.suffix == ".toml":
            import tomllib

            values = tomllib.loads(text.decode())
        else:
            values = json.loads(text)
    except (ValueError, UnicodeDecodeError) as e:
        raise BuildError(f"{path} is not valid {path.suffix.lstrip('.').upper() or 'JSON'}: "
                         f"{e}") from None
    if not isinstance(values, dict):
        raise BuildError(f"{path} must hold a table of settings, not a {type(values).__name__}")
    return {str(k).replace("-", "_"): v for k, v in values.items()}


def _same(v: Any) -> Any:
    return v


def _items(v: Any) -> Any:
    """A comma-separated flag as its list of items (a list from a file stays as it is)."""
    if isinstance(v, str):
        return [x.strip() for x in v.split(",") if x.strip()]
    return v


# The settings given as lists: a flag is text, a file may hold either.
_LISTS: dict[str, Callable[[Any], Any]] = dict.fromkeys(
    ("rotations", "augment_splits", "formats", "split"), _items)


@functools.cache
def _settings() -> TypeAdapter[BuildConfig]:
    """The pydantic model of BuildConfig: the types of the flags and of a config file."""
    return TypeAdapter(BuildConfig)


def _one_line(e: ValidationError) -> str:
    err = e.errors()[0]
    name, *rest = err["loc"] or ("settings",)
    where = f"--{str(name).replace('_', '-')}" + "".join(f"[{p}]" for p in rest)
    more = f" (and {e.error_count() - 1} more)" if e.error_count() > 1 else ""
    return f"{where}: {err['msg']}, got {err['input']!r}{more}"


def store_spec(store: Store) -> tuple[Any, ...]:
    """What a worker process needs to open the same store itself."""
    if isinstance(store, LocalStore):
        return ("local", str(store.root))
    if isinstance(store, S3Store):
        return ("s3", store.bucket, store.prefix, store.endpoint)
    raise TypeError(f"cannot hand {store!r} to a worker process")


def _open_spec(spec: tuple[Any, ...]) -> Store:
    if spec[0] == "local":
        return LocalStore(spec[1])
    endpoint = spec[3]
    # boto3 fills a None endpoint with the AWS default; in-process moto patches that one.
    if endpoint and "amazonaws.com" in endpoint:
        endpoint = None
    return S3Store(s3_client(endpoint), spec[1], spec[2])


@dataclass
class CropResult:
    """One annotation inside a worker, between its reading, its images and its text."""

    status: str | None = None
    crop: Crop | None = None
    split: str = ""
    bucket: int = 0  # the group's split bucket (inputs.csv)
    digest: str | None = None
    problems: list[Problem] = field(default_factory=list)
    group: str = ""  # the split group (source frame)
    size: tuple[int, int] = (0, 0)  # the crop's width and height
    shape: list[tuple[float, float, int]] | None = None  # unrotated points / size, visibility
    outs: list[export.Output] = field(default_factory=list)
    rgbs: list[np.ndarray | None] = field(default_factory=list)
    entries: list[tuple[str, str, int]] = field(default_factory=list)  # file, sha256, size


class Done(NamedTuple):  # a tuple: one per crop through the result pipe
    """What the main process needs of one crop (its text travels in its chunk's streams, and
    so do the names of the files it wrote: its manifest entries)."""

    status: str | None
    problems: list[Problem]
    digest: bytes | None  # the first 128 bits of the image's sha256: enough to tell images apart
    split: str
    group: str
    outputs: int
    # The unrotated points / size and visibilities as packed (x, y, v) doubles: one object to
    # pickle rather than 25 (and no file names) [measured: a chunk's result pickles in 48 us,
    # was 135; unpickles in 68 us, was 168].
    shape: bytes | None
    synthetic: bool  # rendered by `conedata demo`, not cut from a camera frame


@dataclass
class ChunkOut:
    """A chunk's crops in order and, per output stream, the bytes each crop adds to it: the
    bytes themselves wait in the chunk's segment file, streams back to back in `spans` order."""

    crops: list[Done]
    segment: str  # the file the worker left the chunk's stream bytes in
    spans: dict[str, list[int]]  # release-relative file -> bytes of each crop, in crop order

    def __reduce__(self) -> tuple[Any, ...]:
        # Crops pickled as plain tuples: a NamedTuple is pickled through a Python-level
        # __getnewargs__ each, two thirds of a chunk's pickling [measured: 480 -> 170 us].
        return _chunk_out, ([tuple(c) for c in self.crops], self.segment, self.spans)

    def _layout(self) -> Iterator[tuple[str, int, list[int]]]:
        """(stream, where its bytes start in the segment, each crop's share), in file order."""
        at = 0
        for rel, sizes in self.spans.items():
            yield rel, at, sizes
            at += sum(sizes)

    def streams(self, drop: set[int] | frozenset[int] = frozenset()) -> dict[str, memoryview]:
        """Per stream, the bytes to append: those of the crops at positions `drop` cut out."""
        total = sum(sum(sizes) for sizes in self.spans.values())
        with open(self.segment, "rb", buffering=0) as f:
            data = memoryview(f.read(total))
        if len(data) != total:
            raise RuntimeError(f"{self.segment} holds {len(data)} of the chunk's {total} bytes")
        out = {}
        for rel, at, sizes in self._layout():
            if not drop:
                out[rel] = data[at:at + sum(sizes)]
                continue
            parts = []
            for i, n in enumerate(sizes):
                if i not in drop:
                    parts.append(data[at:at + n])
                at += n
            out[rel] = memoryview(b"".join(parts))
        return out

    def files(self, i: int) -> list[str]:
        """The files the crop at position `i` wrote: the names of its manifest entries."""
        for rel, at, sizes in self._layout():
            if rel == MANIFEST_STAGE and sizes[i]:
                with open(self.segment, "rb") as f:
                    f.seek(at + sum(sizes[:i]))
                    entries = f.read(sizes[i]).decode()
                return list(json.loads("{" + entries[1:] + "}"))
        return []


def _chunk_out(rows: list[tuple[Any, ...]], segment: str, spans: dict[str, list[int]]) -> ChunkOut:
    return ChunkOut([Done._make(r) for r in rows], segment, spans)


@dataclass(frozen=True)
class Task:
    items: list[Annotated]
    config: BuildConfig
    root: str
    threads: int
    segment: str  # where the worker leaves the chunk's stream bytes (see _segments)

    def __reduce__(self) -> tuple[Any, ...]:
        # Items as plain tuples, as ChunkOut's crops [measured: a task pickles in 22 us, was 102].
        return _task, ([tuple(it) for it in self.items], self.config, self.root, self.threads,
                       self.segment)


def _task(rows: list[tuple[Any, ...]], config: BuildConfig, root: str, threads: int,
          segment: str) -> Task:
    return Task([Annotated._make(r) for r in rows], config, root, threads, segment)


_STORE: Store | None = None
_IO_THREADS: dict[int, ThreadPoolExecutor] = {}  # by process: a forked child starts its own


def _io_pool(threads: int) -> ThreadPoolExecutor:
    """This process's reader threads, kept across chunks: a pool per chunk meant new threads
    and so a new S3 connection per thread for every 64 crops [measured: 6,000 per 25k]."""
    pool = _IO_THREADS.get(os.getpid())
    if pool is None:
        pool = _IO_THREADS[os.getpid()] = ThreadPoolExecutor(threads, thread_name_prefix="build-io")
    return pool


# A crop makes thousands of short-lived objects and few cycles: the default young-generation
# collection every 700 allocations cost 30 us a crop, 5% of the build [measured].
GC_THRESHOLD = (10_000, 10, 10)


@contextlib.contextmanager
def _fewer_collections() -> Iterator[None]:
    old = gc.get_threshold()
    gc.set_threshold(*GC_THRESHOLD)
    try:
        yield
    finally:
        gc.set_threshold(*old)


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _die_with(parent: int) -> None:
    """Have the kernel kill this process when its parent dies (Linux): a build killed with
    -9 must not leave its workers running."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent:  # the parent died before the request was made
        os._exit(1)


def _init_worker(spec: tuple[Any, ...], parent: int) -> None:
    global _STORE
    _die_with(parent)
    _STORE = _open_spec(spec)
    cv2.setNumThreads(1)
    gc.set_threshold(*GC_THRESHOLD)


def _load(store: Store, item: Annotated, cfg: BuildConfig) -> tuple[CropResult, bytes | None]:
    """Read and check the annotation, then (if it is usable) read the image: I/O only."""
    res = CropResult()
    images = {item.name} if item.has_image else set()
    collisions = {item.name: item.collides_with} if item.collides_with else {}
    res.status, got = filters.read_crop(item.name, filters.fetch(store, layout.annotation_key(item.name)),
                                        images, collisions)
    if isinstance(got, Problem):
        res.problems.append(got)
        return res, None
    if item.has_meta and (got.source is None or got.color is None):
        got = _with_crop_meta(store, got)
    res.crop = got
    res.group = group_of(got.name, got.source)
    res.bucket = bucket(res.group, cfg.salt)
    res.split = split_of_bucket(res.bucket, cfg.split)
    data = filters.fetch(store, got.image_key, filters.MAX_BYTES)  # refused before it is read
    if isinstance(data, TooLarge):
        res.problems.append(Problem("image_too_large", got.image_key, f"{data.size} bytes"))
        return res, None
    if isinstance(data, Exception):
        res.problems.append(Problem("unreadable", got.image_key, f"{type(data).__name__}: {data}"))
        return res, None
    return res, data


def _with_crop_meta(store: Store, crop: Crop) -> Crop:
    """Fill a crop's missing source/colour from the record `conedata crop` left beside it."""
    data = filters.fetch(store, layout.crop_info_key(crop.name))
    info = parse_crop_info(data if isinstance(data, bytes) else None) or CropInfo()
    return replace(crop, source=crop.source or info.source, color=crop.color or info.color)


def process_chunk(task: Task, store: Store | None = None) -> ChunkOut:
    """Read, check, transform, encode and write every output of a chunk of annotations."""
    store = store or _STORE
    assert store is not None
    cfg = task.config
    plan = _Plan.of(cfg, task.root)
    if task.threads:
        loaded: Iterable[tuple[CropResult, bytes | None]] = filters.bounded_map(
            lambda it: _load(store, it, cfg), task.items, task.threads,
            pool=_io_pool(task.threads))
    else:
        loaded = [_load(store, it, cfg) for it in task.items]  # parse a chunk in one go
    # Checks by the header's size first, the chunk's crops in a row, where the decoder has not
    # yet pushed the interpreter out of the CPU caches (as the text pass below) [measured:
    # 30 -> 15 us a crop]; kept only if the decoded image has that size.
    checked = {} if task.threads else {
        i: (size, filters.check_crop(res.crop, *size)) for i, (res, data) in enumerate(loaded)
        if data is not None and res.crop is not None and (size := filters.image_size(data))}
    results = []
    for i, (res, data) in enumerate(loaded):
        results.append(res)
        crop = res.crop
        if data is None or crop is None:
            continue
        res.digest = hashlib.sha256(data).hexdigest()
        img = filters.decode(crop.image_key, data)
        if isinstance(img, Problem):
            res.problems.append(img)
            continue
        h, w = img.shape[:2]
        res.size = (w, h)
        early = checked.get(i)
        errors, warnings = early[1] if early and early[0] == (w, h) else filters.check_crop(crop, w, h)
        res.problems += errors + warnings
        if errors or (warnings and cfg.drop == "warnings"):
            continue
        _render(crop, res.split, img, plan, res)
    # The text of the whole chunk in a second pass, after its images: the codecs' pixel
    # buffers push the interpreter's own data out of the CPU caches between crops.
    crops, parts = [], {}  # parts: stream -> one bytes per crop (b"" for a crop without)
    for i, res in enumerate(results):
        crop = res.crop
        recs: dict[str, bytes] = {}
        if res.outs and crop is not None:
            recs = export.crop_records(res.outs, cfg.formats, res.rgbs)
            recs[MANIFEST_STAGE] = "".join([_entry(*e) for e in res.entries]).encode()
            recs[INPUTS] = (f"{_csv(crop.name)},{_csv(res.group)},{res.bucket},{res.split},"
                            f"{res.size[0]},{res.size[1]},{res.digest},"
                            f"{crop.annotation_sha256}\n").encode()
        for rel, data in recs.items():
            parts.setdefault(rel, [b""] * len(results))[i] = data
        crops.append(Done(res.status, res.problems,
                          bytes.fromhex(res.digest[:32]) if res.digest else None,
                          res.split, res.group, len(res.outs), res.shape and struct.pack(
                              f"<{3 * len(res.shape)}d", *itertools.chain.from_iterable(res.shape)),
                          synth.is_synthetic(res.group)))
    _put_segment(task.segment, [b"".join(v) for v in parts.values()])
    return ChunkOut(crops, task.segment, {rel: [len(d) for d in v] for rel, v in parts.items()})


def _put_segment(path: str, blobs: list[bytes]) -> None:
    """Write `blobs` back to back from the start of the file, over what an earlier chunk left
    there. A chunk's text (~430 KB at 128 crops) went through the result pipe before: pickled,
    pushed 64 KB at a time with the worker waiting on the main process in between, unpickled
    [measured at 25k: a worker's result sends 0.12 -> 0.075 s of CPU]."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_CLOEXEC, 0o600)
    try:
        at = 0
        for blob in blobs:
            view = memoryview(blob)
            while view:
                n = os.pwrite(fd, view, at)
                view, at = view[n:], at + n
    finally:
        os.close(fd)


@dataclass(frozen=True)
class _Plan:
    """What every crop of a chunk shares, worked out once per chunk rather than per crop."""

    cfg: BuildConfig
    keep: tuple[int, ...]  # the template indices the release keeps
    base: str  # the release root, ending in a slash
    params: list[int]  # JPEG encoder settings
    views: dict[str, list[tuple[int, bool, int]]]  # split -> (variant, mirrored, rotation)
    folders: dict[str, list[str]]  # split -> each format's image folder, ending in a slash
    label_files: bool  # a per-image label file (YOLO txt, legacy JSON) is written
    npz: bool

    @classmethod
    def of(cls, cfg: BuildConfig, root: str) -> _Plan:
        keep, _, _, _ = export.keypoint_layout(cfg.keypoints)
        return cls(cfg, tuple(keep), root + "/", [cv2.IMWRITE_JPEG_QUALITY, cfg.quality],
                   {s: cfg.views(s) for s in SPLITS},
                   {s: export.image_paths(cfg.formats, s, "") for s in SPLITS},
                   bool({"yolo", "legacy"} & set(cfg.formats)), "npz" in cfg.formats)


def _render(crop: Crop, split: str, img: np.ndarray, plan: _Plan, res: CropResult) -> None:
    cfg, keep, base = plan.cfg, plan.keep, plan.base
    h, w = img.shape[:2]
    stem = name_stem(crop.name)
    # Crop and resize once per variant, mirror once per variant; only rotations per output.
    bases: dict[tuple[int, bool], tuple[np.ndarray, list[tuple[float, float]], tuple[int, ...]]] = {}
    source, color, labeler = res.group, crop.color or "unknown_cone", crop.labeler or ""
    folders = plan.folders[split]
    for variant, mirrored, rotation in plan.views[split]:
        got = bases.get((variant, mirrored))
        if got is None:
            box = None
            if variant:
                seed = hashlib.sha256(f"{cfg.salt}:{crop.name}:{variant}".encode()).digest()
                rng = random.Random(int.from_bytes(seed[:8], "big"))
                box = augment.jitter_box(augment.as_points(crop.keypoints), crop.visibility, w, h,
                                         cfg.crop_jitter, rng)
            b_img, b_pts, vis = augment.apply_xy(
                img, crop.keypoints, crop.visibility, box=box, size=cfg.size, mirrored=mirrored)
            b_vis = tuple(vis[k] for k in keep)
            got = bases[(variant, mirrored)] = (b_img, augment.clamp_hidden(
                [b_pts[k] for k in keep], b_vis, b_img.shape[1], b_img.shape[0]), b_vis)
        base_img, kept, visibility = got
        bh, bw = base_img.shape[:2]
        # Points in plain floats, image by cv2: numpy on six points cost more than the maths.
        out_img = augment.rotate_image(base_img, rotation)
        oid = f"{stem}_r{rotation:03d}" + (f"_c{variant}" if variant else "") + ("_m" if mirrored else "")
        ok, enc = cv2.imencode(".jpg", out_img, plan.params)
        if not ok:
            raise RuntimeError(f"JPEG encoding failed for {oid}")
        jpeg = memoryview(enc).cast("B")  # hashed and written without a copy
        digest, size = hashlib.sha256(jpeg).hexdigest(), len(jpeg)
        out = export.Output(
            id=oid, file=f"{oid}.jpg", split=split, crop=crop.name, source=source, color=color,
            labeler=labeler, rotation=rotation, variant=variant, mirrored=mirrored,
            width=out_img.shape[1], height=out_img.shape[0],
            keypoints=augment.rotate_xy(kept, rotation, bw, bh), visibility=visibility)
        first = ""
        for folder in folders:
            rel = folder + out.file
            if not first:
                _write(base + rel, jpeg)
                first = rel
            else:
                try:
                    os.link(base + first, base + rel)  # same bytes, one copy on disk
                except OSError:
                    _write(base + rel, jpeg)
            res.entries.append((rel, digest, size))
        if plan.label_files:
            for rel, data in export.label_files(out, cfg.formats).items():
                _write(base + rel, data)
                res.entries.append((rel, hashlib.sha256(data).hexdigest(), len(data)))
        if rotation == 0 and not variant and not mirrored:
            res.shape = [(x, y, v) for (x, y), v in zip(
                augment.normalize_xy(out.keypoints, out.width, out.height), out.visibility,
                strict=True)]
        res.outs.append(out)
        res.rgbs.append(cv2.cvtColor(out_img, cv2.COLOR_BGR2RGB) if plan.npz else None)


def _write(path: str, data: bytes | memoryview) -> None:
    """Write a new file (the release's thousands of small images: no buffered file object)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o666)
    try:
        write_all(fd, data)
    finally:
        os.close(fd)


def _pool(store: Store, workers: int) -> ProcessPoolExecutor | None:
    """Worker processes, forked now while this process is still small: children of a parent
    that already holds the store listing copy it page by page as reference counts change."""
    if workers <= 1:
        return None
    ctx = multiprocessing.get_context("fork")
    pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                               initargs=(store_spec(store), os.getpid()))
    pool.submit(int).result()  # fork start method: every worker is started on the first task
    return pool


IN_FLIGHT = 2  # chunks per worker submitted ahead of the one the main process consumes


def _segments(folder: Path, workers: int) -> Iterator[str]:
    """A segment file for each task in turn, reused once its chunk is consumed: `_run` submits
    a task only after the one IN_FLIGHT x workers before it was consumed."""
    folder.mkdir(exist_ok=True)
    return itertools.cycle([str(folder / str(i)) for i in range(IN_FLIGHT * max(workers, 1))])


def _run(tasks: Iterable[Task], store: Store, pool: ProcessPoolExecutor | None,
         workers: int) -> Iterator[tuple[Task, ChunkOut]]:
    """Each task with its result, in order, with at most IN_FLIGHT x workers chunks in flight."""
    if pool is None:
        for task in tasks:
            yield task, process_chunk(task, store)
        return
    pending: deque[tuple[Task, Future[ChunkOut]]] = deque()
    for task in tasks:
        pending.append((task, pool.submit(process_chunk, task)))
        if len(pending) >= IN_FLIGHT * workers:
            task, fut = pending.popleft()
            yield task, fut.result()
    while pending:
        task, fut = pending.popleft()
        yield task, fut.result()


@dataclass
class Summary:
    """What a build did, for the table at the end and for the manifest."""

    out: str
    crops: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SPLITS, 0))
    groups: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SPLITS, 0))
    outputs: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SPLITS, 0))
    dropped: dict[str, int] = field(default_factory=dict)
    excluded: dict[str, int] = field(default_factory=dict)  # rejected / unlabelled, by design
    warnings: dict[str, int] = field(default_factory=dict)
    statuses: dict[str, int] = field(default_factory=dict)
    errors: int = 0
    synthetic: int = 0  # crops of the release rendered by `conedata demo`
    placeholder_id: bool = False  # dataset-metadata.json's id is the default: set it to upload
    zip: str | None = None
    stale_zip: str | None = None  # the replaced release's archive, deleted
    leftover: str | None = None  # the replaced release, if it could not be deleted

    def realised(self) -> dict[str, float]:
        total = sum(self.crops.values()) or 1
        return {s: round(self.crops[s] / total, 4) for s in SPLITS}

    def table(self) -> str:
        r = self.realised()
        lines = [f"{'split':<6} {'crops':>7} {'groups':>7} {'outputs':>8} {'share':>7}"]
        for s in SPLITS:
            lines.append(f"{s:<6} {self.crops[s]:>7} {self.groups[s]:>7} {self.outputs[s]:>8} "
                         f"{r[s]:>7.1%}")
        lines.append(f"{'total':<6} {sum(self.crops.values()):>7} {sum(self.groups.values()):>7} "
                     f"{sum(self.outputs.values()):>8}")
        for title, counts in (("dropped (errors)", self.dropped), ("warnings", self.warnings),
                              ("left out by design", self.excluded)):
            if counts:
                lines.append(f"{title}: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
        lines.append(f"release: {self.out}" + (f"  zip: {self.zip}" if self.zip else ""))
        if self.stale_zip:
            lines.append(f"deleted {self.stale_zip}: the archive of the release this one replaced")
        if self.placeholder_id:
            lines.append(f"Kaggle: dataset-metadata.json has the placeholder id {PLACEHOLDER_KAGGLE_ID}; "
                         f"rebuild with --kaggle-id OWNER/SLUG before `kaggle datasets create -p "
                         f"{self.out} --dir-mode zip`")
        if self.leftover:
            lines.append(f"the release it replaced could not be deleted: {self.leftover}")
        return "\n".join(lines)


def build(store: Store, out: str | os.PathLike[str], cfg: BuildConfig, *, workers: int = 0,
          overwrite: bool = False, progress: bool = False,
          listing: ListingChild | None = None) -> Summary:
    """Build the release of `store` into the folder `out`; `listing`, if given, is the listing
    of `store` already under way (else the store is listed here).

    At every instant --out holds the earlier release or the new one: the new one is staged in
    `<out>.partial` and swapped in by one atomic exchange of the two names; a build killed on
    the way leaves a journal of the swap, which the next build of `out` finishes."""
    from tqdm import tqdm

    cfg.check()
    workers = workers or os.cpu_count() or 1
    out = Path(out).resolve()
    with _only_build_of(out):
        _clean_after_dead_builds(out, keep=listing.folder if listing else None)
        _check_out(out, store, overwrite)
        stage = out.with_name(out.name + ".partial")
        if stage.exists() and not (stage / STAGE_MARK).exists():
            raise BuildError(f"{stage} is in the way: a build stages the release there, and "
                             "this folder is not one a build left behind; move it")
        remove_tree(stage)  # what an interrupted build left: perhaps a whole release
        stage.mkdir(parents=True)
        (stage / STAGE_MARK).touch()
        with _fewer_collections():
            pool = _pool(store, workers)
            try:
                summary = _build(store, out, stage, cfg, workers, pool, progress, tqdm, listing)
                if cfg.archive == "zip":
                    files = [str(p.relative_to(stage)) for p in stage.rglob("*")
                             if p.is_file() and p.name != STAGE_MARK]
                    export.write_zip(stage, _zip_partial(out), files)
            except BaseException:
                with contextlib.suppress(OSError):  # the error that got us here is the one to tell
                    remove_tree(stage)
                    _zip_partial(out).unlink(missing_ok=True)
                raise
            finally:
                if pool is not None:
                    pool.shutdown(cancel_futures=True)
        new = _ident(stage)
        _write_journal(out, {"new": new, "zip": cfg.archive == "zip"})
        try:
            done = _finish_swap(out)
        except BaseException:
            if _ident(out) != new:  # the swap failed before it began: the stage goes
                with contextlib.suppress(OSError):
                    remove_tree(stage)
                    _zip_partial(out).unlink(missing_ok=True)
                    _journal(out).unlink(missing_ok=True)
            raise
    summary.stale_zip, summary.leftover = done.stale_zip, done.leftover
    if cfg.archive == "zip":
        summary.zip = str(_zip_of(out))
    return summary


# Beside the release, named after it (the parent folder holds nothing else of ours):
# <out>.partial (the stage, marked by STAGE_MARK), .<out>.swap (the journal of a swap under
# way), .<out>.lock, .<out>.ledger-* (the build's scratch ledger), <out>.zip.partial.
def _zip_of(out: Path) -> Path:
    return out.with_name(out.name + ".zip")


def _zip_partial(out: Path) -> Path:
    return out.with_name(out.name + ".zip.partial")


def _journal(out: Path) -> Path:
    return out.with_name(f".{out.name}.swap")


@contextlib.contextmanager
def _only_build_of(out: Path) -> Iterator[None]:
    """Hold the lock of `out` (a second build of it meanwhile is refused). The lock goes with
    the process that holds it, so what a killed build left is known to be dead here."""
    out.parent.mkdir(parents=True, exist_ok=True)
    path = out.with_name(f".{out.name}.lock")
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise BuildError(f"another build is writing {out} (it holds {path})") from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:  # not a lock file its holder unlinked as we opened it
            break
        os.close(fd)
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)  # while still held: the next build makes its own
        os.close(fd)


def _clean_after_dead_builds(out: Path, keep: Path | None) -> None:
    """Finish a swap a killed build began; delete the scratch ledgers and partial zips that
    builds of `out` left (with the lock held, no live build of `out` owns them)."""
    if _journal(out).exists():
        _finish_swap(out)
    pattern = glob.escape(f".{out.name}.") + "*"
    for path in out.parent.glob(pattern):
        tail = path.name[len(out.name) + 2:]
        if path != keep and tail.startswith(("ledger-", "replaced-")):
            with contextlib.suppress(OSError):  # reported when it was left; tried again next time
                remove_tree(path)
    _zip_partial(out).unlink(missing_ok=True)


def _write_journal(out: Path, state: dict[str, Any]) -> None:
    tmp = out.with_name(f".{out.name}.swap.tmp")
    tmp.write_text(json.dumps(state))
    os.replace(tmp, _journal(out))


@dataclass
class _Swapped:
    stale_zip: str | None = None
    leftover: str | None = None


def _ident(path: Path) -> list[int] | None:
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return [st.st_dev, st.st_ino]


def _finish_swap(out: Path) -> _Swapped:
    """Carry out (or finish) the swap the journal describes: the stage it names takes the
    place of --out, the earlier release is deleted, then its zip is put in place."""
    try:
        state = json.loads(_journal(out).read_text())
        new, with_zip = list(state["new"]), bool(state["zip"])
    except (OSError, ValueError, KeyError, TypeError):  # a journal cut short: no swap began
        _journal(out).unlink(missing_ok=True)
        return _Swapped()
    stage, target, done = out.with_name(out.name + ".partial"), _zip_of(out), _Swapped()
    if _ident(stage) == new:  # not swapped yet
        (stage / STAGE_MARK).unlink(missing_ok=True)
        if is_release_zip(target):
            # The earlier release's archive goes first: never beside the new release.
            target.unlink()
            done.stale_zip = None if with_zip else str(target)
        if out.exists():
            _exchange(stage, out)  # now `stage` holds the earlier release
        else:
            os.rename(stage, out)
    if _ident(out) == new:
        if with_zip and _zip_partial(out).exists():
            os.replace(_zip_partial(out), target)
        try:
            if stage.exists():
                remove_tree(stage)
        except OSError as e:
            # Out of the stage's way, where the next build tries again.
            aside = Path(tempfile.mkdtemp(prefix=f".{out.name}.replaced-", dir=out.parent))
            os.replace(stage, aside)
            done.leftover = f"{aside} ({e})"
    _journal(out).unlink(missing_ok=True)
    return done


RENAME_EXCHANGE = 2  # <linux/fs.h>
AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> None:
    """Swap the names of two folders in one step (Linux renameat2); elsewhere, or on a file
    system without it, in two renames that a rerun completes if they are cut between."""
    rename2 = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if rename2 is not None:
        if rename2(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
            return
        err = ctypes.get_errno()
        if err not in (errno.EINVAL, errno.ENOSYS):
            raise OSError(err, os.strerror(err), str(b))
    aside = Path(tempfile.mkdtemp(prefix=f".{b.name}.replaced-", dir=b.parent))
    os.replace(b, aside)
    os.replace(a, b)
    os.replace(aside, a)


def _check_out(out: Path, store: Store, overwrite: bool) -> None:
    """Refuse an output folder whose replacing could lose anything but an earlier release."""
    if out.exists() and not out.is_dir():
        raise BuildError(f"{out} is a file, not a folder")
    if isinstance(store, LocalStore) and store.root.is_relative_to(out):
        raise BuildError(f"{out} holds the store {store.root}: choose another --out")
    archive = out.with_name(out.name + ".zip")
    if archive.exists() and not is_release_zip(archive):
        raise BuildError(f"{archive} is in the way: a rebuild replaces or deletes the archive "
                         "of the release beside it, and this is not one; move it")
    if not out.is_dir() or not any(out.iterdir()):
        return
    if not overwrite:
        raise BuildError(f"{out} exists and is not empty (use --overwrite to replace a release)")
    if not is_release(out):
        raise BuildError(f"{out} is not a conedata release (no manifest.json of ours in it), so "
                         "--overwrite leaves it alone: choose a new or empty folder")


def is_release(folder: Path) -> bool:
    """Whether `folder` holds a release this tool built (its manifest names the tool)."""
    try:
        with open(folder / "manifest.json", "rb") as f:
            head = f.read(1 << 16)  # the manifest of a big release is tens of MB; the head says
    except OSError:
        return False
    return b'\n  "tool": "conedata ' in head


def is_release_zip(path: Path) -> bool:
    """Whether `path` is an archive of a release this tool built (`--archive zip`)."""
    try:
        with zipfile.ZipFile(path) as zf, zf.open("manifest.json") as f:
            return b'\n  "tool": "conedata ' in f.read(1 << 16)
    except (OSError, KeyError, zipfile.BadZipFile):
        return False


def remove_tree(root: Path, threads: int = 8) -> None:
    """Delete a folder like `shutil.rmtree` (symlinks are removed, never followed), unlinking
    each folder's files on threads: where the disk is mounted with `discard`, as here, an
    unlink waits ~0.1 ms for the device [measured: 115 us a file alone, 55 on threads], 12 s
    for a release of 100,000 crops."""
    if os.path.islink(root):
        os.unlink(root)  # the link, never what it points to
        return
    with ThreadPoolExecutor(threads) as pool:
        for folder, dirs, files in os.walk(root, topdown=False):
            links = [d for d in dirs if os.path.islink(os.path.join(folder, d))]
            names = [os.path.join(folder, n) for n in files + links]
            for i in range(0, len(names), 4096):  # a folder at a time, in bounded batches
                list(pool.map(os.unlink, names[i:i + 4096], chunksize=256))
            os.rmdir(folder)


def _build(store: Store, out: Path, stage: Path, cfg: BuildConfig, workers: int,
           pool: ProcessPoolExecutor | None, progress: bool, tqdm: Any,
           listing: ListingChild | None) -> Summary:
    # The listing, digests, groups and problems live in SQLite, not in this process: its memory
    # grew with the store [measured: 0.33 KB a crop, 31 MB for the listing of 100,000].
    with contextlib.ExitStack() as stack:
        if listing is not None:
            ledger = listing.ledger()  # in the listing's folder, which its owner deletes
            stack.callback(ledger.close)
        else:
            folder = scratch_folder(out)
            stack.callback(shutil.rmtree, folder)
            ledger = Ledger(folder / "ledger.sqlite")
            stack.callback(ledger.close)
            ledger.fill(store, sizes=False)  # by name only: each read checks the size first
        return _build_from(ledger, store, out, stage, cfg, workers, pool, progress, tqdm)


def _build_from(ledger: Ledger, store: Store, out: Path, stage: Path, cfg: BuildConfig,
                workers: int, pool: ProcessPoolExecutor | None, progress: bool,
                tqdm: Any) -> Summary:
    summary = Summary(out=str(out))
    _, names, _, _ = export.keypoint_layout(cfg.keypoints)
    for s in SPLITS:
        for rel in export.image_paths(cfg.formats, s, "x"):
            (stage / rel).parent.mkdir(parents=True, exist_ok=True)
        if "yolo" in cfg.formats:
            (stage / f"yolo/labels/{s}").mkdir(parents=True, exist_ok=True)
    if "legacy" in cfg.formats:
        (stage / "legacy/annotations").mkdir(parents=True, exist_ok=True)
    threads = 16 if isinstance(store, S3Store) else 0
    # Each worker reads the annotation, places the crop's group in its split (a pure function
    # of salt and group, so before and independent of any augmentation) and renders it.
    crops = ledger.annotated()
    segments = _segments(stage / SEGMENTS, workers)
    tasks = (Task(chunk, cfg, str(stage), threads, next(segments))
             for chunk in iter(lambda: list(itertools.islice(crops, CHUNK)), []))
    writer = export.Writer(stage, cfg.formats, names, cfg.size, cfg.license)
    dups = filters.Duplicates(ledger)
    mean = _MeanShape(len(names))
    writer.stream(MANIFEST_STAGE)
    writer.stream(INPUTS).write((",".join(export.INPUT_COLUMNS) + "\n").encode())
    bar = tqdm(total=ledger.count_annotated(), desc="build", unit="crop", disable=not progress)
    # One transaction for the whole run: a commit per chunk wrote out the pages it dirtied
    # each time, and the pages it adds are new, so not journaled [measured at 25k: commits
    # 0.07 -> 0.003 s of the main process's CPU].
    with ledger.transaction():
        for task, chunk in _run(tasks, store, pool, workers):
            bar.update(len(chunk.crops))
            drop, groups, problems = set(), set(), []
            # Bytes only count for crops without errors: a broken one keeps no name.
            hashed = [i for i, done in enumerate(chunk.crops) if done.digest and not any(
                p.severity == "error" for p in done.problems)]
            dup_of = dict(zip(hashed, dups.see_all(
                [(task.items[i].name, chunk.crops[i].digest) for i in hashed]), strict=True))
            for i, done in enumerate(chunk.crops):
                if done.status:
                    summary.statuses[done.status] = summary.statuses.get(done.status, 0) + 1
                dup = dup_of.get(i)
                if dup:
                    drop.add(i)
                    for rel in chunk.files(i):
                        (stage / rel).unlink()
                    problems.append(dup)
                    continue
                problems += done.problems
                if not done.outputs:
                    continue
                summary.crops[done.split] += 1
                summary.synthetic += done.synthetic
                groups.add((done.split, done.group))
                summary.outputs[done.split] += done.outputs
                if done.shape:
                    mean.add(done.shape)
            ledger.add_groups(groups)
            # Problems go to the ledger as found (a store of mostly unlabelled crops has many).
            ledger.add_problems(_rows(problems))
            writer.write(chunk.streams(drop))
    bar.close()
    shutil.rmtree(stage / SEGMENTS)
    writer.finish(summary.outputs)
    summary.groups = dict.fromkeys(SPLITS, 0) | ledger.group_counts()
    found = (Problem(*row) for row in ledger.problems())
    rep = filters.summary("", found, {"crops_in_release": sum(summary.crops.values())})
    rep.pop("store")
    _tally(summary, rep["reasons"], cfg)
    with open(stage / "validation.json", "w") as fp:
        filters.write_report(fp, rep, (Problem(*row) for row in ledger.problems()))
        fp.write("\n")
    (stage / "keypoints.png").write_bytes(mean.picture(names))
    summary.placeholder_id = cfg.placeholder_id
    (stage / "dataset-metadata.json").write_text(json.dumps(export.kaggle_metadata(
        title=cfg.title, kaggle_id=cfg.kaggle_id, license_name=cfg.license,
        subtitle=f"Cone crops with {len(names)} keypoints, train/val/test, for FS driverless",
        description=_readme(cfg, summary, names, short=True)), indent=2) + "\n")
    (stage / "README.md").write_text(_readme(cfg, summary, names))
    _manifest(stage, cfg, summary, names)
    return summary


def _csv(v: str) -> str:
    return '"' + v.replace('"', '""') + '"' if any(c in v for c in ',"\n') else v


def _rows(problems: Iterable[Problem]) -> Iterator[tuple[str, str, str]]:
    return ((p.reason, p.key, p.message) for p in problems)


def _tally(summary: Summary, reasons: dict[str, dict[str, Any]], cfg: BuildConfig) -> None:
    """The summary's counts from the report's reasons."""
    for reason, info in reasons.items():
        n, sev = info["count"], info["severity"]
        if sev == "error":
            summary.dropped[reason] = summary.dropped.get(reason, 0) + n
            summary.errors += n
        elif sev == "warning":
            bucket_ = summary.dropped if cfg.drop == "warnings" and reason.startswith("geometry:") else summary.warnings
            bucket_[reason] = bucket_.get(reason, 0) + n
        else:
            key = reason.split(":")[0]
            summary.excluded[key] = summary.excluded.get(key, 0) + n


class _MeanShape:
    """Mean normalised point positions of the unrotated outputs (for the datacard picture)."""

    def __init__(self, k: int) -> None:
        # Plain floats, summed in the same order as numpy would: the same IEEE sums, at a
        # tenth of the cost of twelve numpy scalar updates per crop [measured].
        self.sx, self.sy, self.count = [0.0] * k, [0.0] * k, [0] * k

    def add(self, shape: bytes) -> None:
        """Add one crop's points, packed as in `Done.shape`."""
        sx, sy, count = self.sx, self.sy, self.count
        for i, (x, y, v) in enumerate(struct.iter_unpack("<3d", shape)):
            if v:
                sx[i] += x
                sy[i] += y
                count[i] += 1

    @property
    def sum(self) -> np.ndarray:
        return np.array([self.sx, self.sy], dtype=np.float64).T

    @property
    def n(self) -> np.ndarray:
        return np.array(self.count, dtype=np.float64)

    def picture(self, names: Sequence[str]) -> bytes:
        size, pad = 360, 20
        img = np.full((size, size + 215, 3), 255, np.uint8)
        mean = np.where(self.n[:, None] > 0, self.sum / np.maximum(self.n, 1)[:, None], 0.5)
        pts = [(int(pad + x * (size - 2 * pad)), int(pad + y * (size - 2 * pad))) for x, y in mean]
        cv2.rectangle(img, (pad, pad), (size - pad, size - pad), (200, 200, 200), 1)
        _, _, _, skeleton = export.keypoint_layout("all" if len(names) == 6 else "stripe")
        for a, b in skeleton:
            cv2.line(img, pts[a], pts[b], (120, 120, 120), 2, cv2.LINE_AA)
        colors = [KEYPOINT_COLORS[i] for i in export.keypoint_layout(
            "all" if len(names) == 6 else "stripe")[0]]
        for i, ((x, y), name, hexc) in enumerate(zip(pts, names, colors, strict=True)):
            bgr = tuple(int(hexc[j:j + 2], 16) for j in (5, 3, 1))
            cv2.circle(img, (x, y), 7, bgr, -1, cv2.LINE_AA)
            cv2.putText(img, str(i), (x + 9, y - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 2,
                        cv2.LINE_AA)
            cv2.circle(img, (size + 6, 35 + 26 * i), 6, bgr, -1, cv2.LINE_AA)
            cv2.putText(img, f"{i} {name}", (size + 18, 40 + 26 * i), cv2.FONT_HERSHEY_SIMPLEX,
                        0.5, (40, 40, 40), 1, cv2.LINE_AA)
        return cv2.imencode(".png", img)[1].tobytes()


def versions() -> dict[str, str]:
    import PIL
    import pydantic

    return {"conedata": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "opencv": cv2.__version__, "pillow": PIL.__version__, "pydantic": pydantic.__version__,
            "platform": sys.platform}


def _entry(rel: str, digest: str, size: int) -> str:
    """One line of manifest.json's "files" object, comma first (the assembler drops the first)."""
    return f',\n    {export.json_str(rel)}: {{"sha256": "{digest}", "size": {size}}}'


def _worker_dirs(formats: Sequence[str]) -> set[str]:
    """Folders only workers write (their files are already in the staged manifest)."""
    dirs = {"legacy/cone_img", "legacy/annotations"}
    for s in SPLITS:
        dirs |= {f"native/{s}/images", f"coco/images/{s}", f"yolo/images/{s}", f"yolo/labels/{s}"}
    return dirs


def _manifest(stage: Path, cfg: BuildConfig, summary: Summary, names: Sequence[str]) -> None:
    staged = stage / MANIFEST_STAGE
    skip = _worker_dirs(cfg.formats)
    extra = []
    for folder, dirs, files in os.walk(stage):
        rel_dir = os.path.relpath(folder, stage)
        dirs[:] = [d for d in dirs if os.path.normpath(os.path.join(rel_dir, d)) not in skip]
        for name in files:
            rel = name if rel_dir == "." else f"{rel_dir}/{name}"
            if rel not in (MANIFEST_STAGE, STAGE_MARK):
                extra.append(rel)
    extra.sort()
    head = {
        "name": cfg.title,
        "tool": f"conedata {__version__}",
        "versions": versions(),
        "schema_version": SCHEMA_VERSION,
        "config": asdict(cfg),
        "command": cfg.command(),
        "convention": TEMPLATE.convention,
        "keypoints": list(names),
        "rotation_note": export.ROTATION_NOTE,
        "colors": list(CONE_COLORS),
        "split": {"rule": "int.from_bytes(sha256(f'{salt}:{group}')[:8], 'big') % 100",
                  "group": "the crop's source frame (its own name when unknown)",
                  "salt": cfg.salt, "ratios": list(cfg.split), "realised": summary.realised(),
                  "crops": summary.crops, "groups": summary.groups, "outputs": summary.outputs},
        "dropped": summary.dropped,
        "inputs": {"file": INPUTS, "crops": sum(summary.crops.values()),
                   "sha256": export.sha256_file(stage / INPUTS)},
    }
    # In bytes: the staged entries are copied without decoding them [measured: 14 MB of a
    # 25k release, 44 -> 17 ms].
    with open(stage / "manifest.json", "wb") as dst:
        dst.write((json.dumps(head, indent=2)[:-2] + ',\n  "files": {').encode())
        with open(staged, "rb") as src:
            first = src.read(1)  # the comma of the first entry
            if first:
                shutil.copyfileobj(src, dst, 1 << 20)
        for i, rel in enumerate(extra):
            entry = _entry(rel, export.sha256_file(stage / rel), (stage / rel).stat().st_size)
            dst.write((entry[1:] if i == 0 and not first else entry).encode())
        dst.write(b"\n  }\n}\n")
    staged.unlink()


def _loading(cfg: BuildConfig) -> str:
    if "npz" in cfg.formats:
        return ('Load a split in one line:\n\n```python\nimport numpy as np\n'
                'd = np.load("npz/train.npz")  # images (N, S, S, 3), keypoints (N, K, 2), '
                'visibility, ids\n```\n\n')
    if "native" in cfg.formats:
        return ('Load a split:\n\n```python\nimport pandas as pd\n'
                'df = pd.read_csv("native/train/labels.csv")  # image paths relative to '
                'native/train/\n```\n\n')
    return ""


def _readme(cfg: BuildConfig, summary: Summary, names: Sequence[str], short: bool = False) -> str:
    r = summary.realised()
    rows = "\n".join(f"| {s} | {summary.crops[s]} | {summary.groups[s]} | {summary.outputs[s]} | "
                     f"{r[s]:.1%} |" for s in SPLITS)
    table = ("| split | crops | source frames | images | share of crops |\n|---|---|---|---|---|\n"
             + rows)
    order = "\n".join(f"| {i} | `{n}` |" for i, n in enumerate(names))
    _, _, flip, skeleton = export.keypoint_layout(cfg.keypoints)
    size = f"{cfg.size} x {cfg.size} px" if cfg.size else "their native size"
    crops = sum(summary.crops.values())
    if crops and summary.synthetic == crops:
        origin = "Synthetic cone crops (rendered by `conedata demo`, not camera frames)"
    elif summary.synthetic:
        origin = (f"Cone crops from Formula Student camera frames ({summary.synthetic} of the "
                  f"{crops} synthetic, rendered by `conedata demo`)")
    else:
        origin = "Cone crops from Formula Student camera frames"
    intro = (f"{origin}, each with {len(names)} keypoints, "
             f"resized to {size}, split {cfg.split[0]}/{cfg.split[1]}/{cfg.split[2]} by source "
             f"frame. Built by conedata {__version__}.")
    if short:
        return intro + "\n\n" + table + "\n\nSee README.md for the conventions.\n"
    formats = {
        "native": "`native/<split>/images/*.jpg`, `native/<split>/labels.csv` and `labels.jsonl` "
                  "(one row per image; columns below)",
        "coco": "`coco/annotations/<split>.json` (COCO keypoints: flat x, y, v triples; v = 0 "
                "points are 0, 0, 0; bbox = the whole crop) with images in `coco/images/<split>/`",
        "yolo": "`yolo/data.yaml` (`kpt_shape: [K, 3]`, `flip_idx`, class = cone colour), "
                "`yolo/images/<split>/`, `yolo/labels/<split>/*.txt` normalised to [0, 1]",
        "legacy": "`legacy/cone_img/`, `legacy/annotations/<image>.json` (`keypoints`, "
                  "`status`), `legacy/splits/<split>.txt`: loads in the authors' `ConeDataset`",
        "npz": "`npz/<split>.npz`: `images` (N, S, S, 3) uint8 RGB, `keypoints` (N, K, 2) "
               "float32 px, `visibility` (N, K) uint8, `ids` (N,). The images are the pixels "
               "before JPEG encoding (the same resize and rotation as the JPEGs, without the "
               f"JPEG's loss at quality {cfg.quality}): decoding the JPEGs gives pixels a grey "
               "level or two away from them",
    }
    fmt = "\n".join(f"- **{f}**: {formats[f]}" for f in export.FORMATS if f in cfg.formats)
    aug = ", ".join(cfg.augment_splits) or "no split"
    columns = ""
    if "native" in cfg.formats:
        columns = ("Columns of `labels.csv` (`labels.jsonl` has the same fields, points as "
                   "lists):\n\n| column | type | meaning |\n|---|---|---|\n" + "\n".join(
                       f"| `{f['name']}` | {f['type']} | {f['description']} |"
                       for f in export.csv_schema(len(names), names)) + "\n\n")
    return f"""# {cfg.title}

{intro}

{table}

Crops left out: {sum(summary.dropped.values())} with errors, {sum(summary.excluded.values())} rejected or
unlabelled (`validation.json` lists every one with its reason).

## Keypoints

![keypoint order: mean position of each point](keypoints.png)

| index | name |
|---|---|
{order}

Mirror permutation `flip_idx = {flip}`; skeleton (0-based) `{skeleton}`.
Visibility follows COCO: 2 visible, 1 occluded (position estimated), 0 not in the crop.
A point not in the crop (v = 0) is placed on the nearest point of the image's border in
native CSV/JSONL, legacy and npz, so every point lies in [0, W] x [0, H]; COCO and YOLO write
such a point as 0, 0, 0, as their formats say. Use the visibility to leave those points out.

## Coordinates

Points are in pixels of their image, {TEMPLATE.convention}. A rotation by 90 degrees clockwise
maps (x, y) to (H - y, x); resizing maps x to x * W2 / W; normalising is x / W. (Detectron2
assumes COCO keypoints are pixel indices and adds 0.5 on load; these are not pixel indices.)

{export.ROTATION_NOTE}

## Files

{fmt}

{_loading(cfg)}{columns}Always: `manifest.json` (sha256 of every file, the config, tool and library versions),
`inputs.csv` (every crop used, its split bucket and the sha256 of its image and annotation),
`validation.json`, `dataset-metadata.json` (for Kaggle).

To publish on Kaggle, build with `--kaggle-id OWNER/SLUG` (the slug 6-50 characters of a-z, 0-9
and '-'), then upload the release folder: `kaggle datasets create -p <release> --dir-mode zip`.

## How it was built

Splits are assigned per source frame with `sha256("{cfg.salt}:" + frame) % 100` before any
augmentation, so all copies of a crop and all crops of one frame share a split, and adding crops
never moves an old one. Augmented splits: {aug}; rotations {list(cfg.rotations)}; boundary-crop
jitter {cfg.crop_jitter} x {cfg.crop_variants} variants; mirror {cfg.mirror}; JPEG quality
{cfg.quality}; keypoints `{cfg.keypoints}`; dropped: {cfg.drop}. Rebuild with:

```
{cfg.command()}
```

The build is deterministic: the same store contents and command give byte-identical files.
"""
