"""What a worker process does with a chunk of annotations: read, check, transform, encode and
write every output image, and return the chunk's text and tallies (`chunks.ChunkResult`); and
the pool that runs the chunks in order."""

from __future__ import annotations

import ctypes
import gc
import hashlib
import multiprocessing
import os
import random
import signal
import sys
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from conedata import augment, export, filters, images, layout, pool, synth, validate
from conedata.build.chunks import INPUTS, MANIFEST_STAGE, ChunkResult, Done, Task
from conedata.build.config import BuildConfig
from conedata.build.manifest import entry_text
from conedata.export.text import cell
from conedata.ledger import Annotated
from conedata.ledger import stem as name_stem
from conedata.schema import CropInfo, parse_crop_info
from conedata.split import SPLITS, bucket, group_of, split_of_bucket
from conedata.storage import LocalStore, S3Store, Store, TooLarge, open_store, write_all
from conedata.validate import Crop, Problem


def _reopened(store: Store) -> tuple[str, str | None]:
    """The URL and endpoint from which a worker process opens the same store (open_store)."""
    if isinstance(store, S3Store):
        return store.url, store.endpoint
    if isinstance(store, LocalStore):
        return store.url, None
    raise TypeError(f"cannot hand {store!r} to a worker process")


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


_STORE: Store | None = None
_IO_THREADS: dict[int, ThreadPoolExecutor] = {}  # by process: a forked child starts its own


def _io_pool(threads: int) -> ThreadPoolExecutor:
    """This process's reader threads, kept across chunks: a pool per chunk meant new threads
    and so a new S3 connection per thread for every chunk."""
    pool = _IO_THREADS.get(os.getpid())
    if pool is None:
        pool = _IO_THREADS[os.getpid()] = ThreadPoolExecutor(threads, thread_name_prefix="build-io")
    return pool


# A crop makes thousands of short-lived objects and few cycles: the default young-generation
# collection every 700 allocations is a visible share of the build.
GC_THRESHOLD = (10_000, 10, 10)


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _die_with(parent: int) -> None:
    """Have the kernel kill this process when its parent dies (Linux): a build killed with
    -9 must not leave its workers running."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent:  # the parent died before the request was made
        os._exit(1)


def _init_worker(url: str, endpoint: str | None, parent: int) -> None:
    global _STORE
    _die_with(parent)
    _STORE = open_store(url, endpoint)
    gc.set_threshold(*GC_THRESHOLD)


def _load(store: Store, item: Annotated, cfg: BuildConfig) -> tuple[CropResult, bytes | None]:
    """Read and check the annotation, then (if it is usable) read the image: I/O only."""
    res = CropResult()
    present = {item.name} if item.has_image else set()
    collisions = {item.name: item.collides_with} if item.collides_with else {}
    res.status, got = validate.read_crop(item.name, validate.fetch(store, layout.annotation_key(item.name)),
                                         present, collisions)
    if isinstance(got, Problem):
        res.problems.append(got)
        return res, None
    if item.has_meta and (got.source is None or got.color is None):
        got = _with_crop_meta(store, got)
    res.crop = got
    held = filters.review_hold(got.annotation_key, got.review,
                               include_returned=cfg.include_returned,
                               reviewed_only=cfg.reviewed_only)
    if held is not None:  # before its image is read: it is not in this release
        res.problems.append(held)
        return res, None
    res.group = group_of(got.name, got.source)
    res.bucket = bucket(res.group, cfg.salt)
    res.split = split_of_bucket(res.bucket, cfg.split)
    data = validate.fetch(store, got.image_key, images.MAX_BYTES)  # refused before it is read
    if isinstance(data, TooLarge):
        res.problems.append(Problem("image_too_large", got.image_key, f"{data.size} bytes"))
        return res, None
    if isinstance(data, Exception):
        res.problems.append(Problem("unreadable", got.image_key, str(data)))
        return res, None
    return res, data


def _with_crop_meta(store: Store, crop: Crop) -> Crop:
    """Fill a crop's missing source/colour from the record `conedata crop` left beside it."""
    data = validate.fetch(store, layout.crop_info_key(crop.name))
    info = parse_crop_info(data if isinstance(data, bytes) else None) or CropInfo()
    return replace(crop, source=crop.source or info.source, color=crop.color or info.color)


def process_chunk(task: Task, store: Store | None = None) -> ChunkResult:
    """Read, check, transform, encode and write every output of a chunk of annotations."""
    store = store or _STORE
    assert store is not None
    cfg = task.config
    plan = _Plan.of(cfg, task.root)
    if task.threads:
        loaded: Iterable[tuple[CropResult, bytes | None]] = pool.bounded_map(
            lambda it: _load(store, it, cfg), task.items, task.threads,
            pool=_io_pool(task.threads))
    else:
        loaded = [_load(store, it, cfg) for it in task.items]  # parse a chunk in one go
    # Checks by the header's size first, the chunk's crops in a row, where the decoder has not
    # yet pushed the interpreter out of the CPU caches (as the text pass below); kept only if the decoded image has that size.
    checked = {} if task.threads else {
        i: (size, validate.check_crop(res.crop, *size)) for i, (res, data) in enumerate(loaded)
        if data is not None and res.crop is not None and (size := images.image_size(data))}
    results = []
    for i, (res, data) in enumerate(loaded):
        results.append(res)
        crop = res.crop
        if data is None or crop is None:
            continue
        res.digest = hashlib.sha256(data).hexdigest()
        img = validate.decode(crop.image_key, data)
        if isinstance(img, Problem):
            res.problems.append(img)
            continue
        h, w = img.shape[:2]
        res.size = (w, h)
        early = checked.get(i)
        errors, warnings = early[1] if early and early[0] == (w, h) else validate.check_crop(crop, w, h)
        res.problems += errors + warnings
        if not filters.releasable(errors + warnings, cfg.drop):
            continue
        _render(crop, res.split, img, plan, res)
    # The text of the whole chunk in a second pass, after its images: the codecs' pixel
    # buffers push the interpreter's own data out of the CPU caches between crops.
    crops: list[Done] = []
    parts: dict[str, list[bytes]] = {}  # stream -> one bytes per crop (b"" for a crop without)
    for i, res in enumerate(results):
        crop = res.crop
        recs: dict[str, bytes] = {}
        if res.outs and crop is not None:
            recs = export.crop_records(res.outs, cfg.formats, res.rgbs)
            recs[MANIFEST_STAGE] = "".join([entry_text(*e) for e in res.entries]).encode()
            recs[INPUTS] = (f"{cell(crop.name)},{cell(res.group)},{res.bucket},{res.split},"
                            f"{res.size[0]},{res.size[1]},{res.digest},"
                            f"{crop.annotation_sha256}\n").encode()
        for rel, data in recs.items():
            parts.setdefault(rel, [b""] * len(results))[i] = data
        shape = tuple(v for point in res.shape for v in point) if res.shape else None
        crops.append(Done(res.status, res.problems,
                          bytes.fromhex(res.digest[:32]) if res.digest else None,
                          res.split, res.group, len(res.outs), shape,
                          synth.is_synthetic(res.group), tuple(rel for rel, _, _ in res.entries),
                          bool(crop and crop.source), crop.review if crop else None))
    return ChunkResult(crops, parts)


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
        jpeg = enc.data.cast("B")  # hashed and written without a copy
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


def pool_of(store: Store, workers: int) -> ProcessPoolExecutor | None:
    """Worker processes, forked now while this process is still small: children of a parent
    that already holds the store listing copy it page by page as reference counts change."""
    if workers <= 1:
        return None
    ctx = multiprocessing.get_context("fork")
    # One OpenCV thread per worker, inherited: a forked child that reconfigures OpenCV's thread
    # pool waits forever on the parent's pool threads (a process that ran OpenCV in parallel
    # before the build: a notebook, a test session), while one that inherits 1 never touches it.
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                                   initargs=(*_reopened(store), os.getpid()))
        pool.submit(int).result()  # fork start method: every worker is started on the first task
    finally:
        cv2.setNumThreads(threads)
    return pool


IN_FLIGHT = 2  # chunks per worker submitted ahead of the one the main process consumes


def run(tasks: Iterable[Task], store: Store, pool: ProcessPoolExecutor | None,
        workers: int) -> Iterator[tuple[Task, ChunkResult]]:
    """Each task with its result, in order, with at most IN_FLIGHT x workers chunks in flight."""
    if pool is None:
        for task in tasks:
            yield task, process_chunk(task, store)
        return
    pending: deque[tuple[Task, Future[ChunkResult]]] = deque()
    for task in tasks:
        pending.append((task, pool.submit(process_chunk, task)))
        if len(pending) >= IN_FLIGHT * workers:
            task, fut = pending.popleft()
            yield task, fut.result()
    while pending:
        task, fut = pending.popleft()
        yield task, fut.result()
