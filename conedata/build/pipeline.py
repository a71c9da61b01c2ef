"""`build`: list the store, run its chunks on the workers, append their records in order, write
the aggregate files, the manifest and the datacard into the stage, then swap it in."""

from __future__ import annotations

import contextlib
import gc
import itertools
import json
import os
import shutil
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from conedata import export, validate
from conedata.build import datacard, staging
from conedata.build.chunks import CHUNK, INPUTS, MANIFEST_STAGE, Task
from conedata.build.config import BuildConfig
from conedata.build.estimate import SizeEstimate
from conedata.build.manifest import write_manifest
from conedata.build.summary import Summary, tally
from conedata.build.worker import GC_THRESHOLD, pool_of, run
from conedata.ledger import Ledger, scratch_folder
from conedata.problems import Problem, write_report
from conedata.problems import summary as report_summary
from conedata.split import SPLITS
from conedata.storage import S3Store, Store


@contextlib.contextmanager
def _fewer_collections() -> Iterator[None]:
    old = gc.get_threshold()
    gc.set_threshold(*GC_THRESHOLD)
    try:
        yield
    finally:
        gc.set_threshold(*old)


def build(store: Store, out: str | os.PathLike[str], cfg: BuildConfig, *, workers: int = 0,
          overwrite: bool = False, progress: bool = False) -> Summary:
    """Build the release of `store` into the folder `out`.

    At every instant `out` holds the earlier release or the new one: the new one is staged in
    `<out>.partial` and swapped in by one atomic exchange of the two names; a build killed on
    the way leaves a journal of the swap, which the next build of `out` finishes."""
    from tqdm import tqdm

    workers = workers or os.cpu_count() or 1
    out = Path(out).resolve()
    with staging.only_build_of(out):
        staging.clean_after_dead_builds(out)
        staging.check_out(out, store, overwrite)
        stage = staging.new_stage(out)
        with _fewer_collections():
            pool = pool_of(store, workers)
            try:
                summary = _build(store, out, stage, cfg, workers, pool, progress, tqdm)
                if cfg.archive == "zip":
                    export.write_zip(stage, staging.zip_partial(out), staging.staged_files(stage))
            except BaseException:
                with contextlib.suppress(OSError):  # the error that got us here is the one to tell
                    staging.discard_stage(out)
                raise
            finally:
                if pool is not None:
                    pool.shutdown(cancel_futures=True)
        done = staging.swap_in(out, with_zip=cfg.archive == "zip")
    summary.stale_zip, summary.leftover = done.stale_zip, done.leftover
    if cfg.archive == "zip":
        summary.zip = str(staging.zip_of(out))
    return summary


def _build(store: Store, out: Path, stage: Path, cfg: BuildConfig, workers: int,
           pool: ProcessPoolExecutor | None, progress: bool, tqdm: Any) -> Summary:
    # The listing, digests, groups and problems live in SQLite, not in this process: its memory
    # grew with the store.
    folder = scratch_folder(out)
    try:
        ledger = Ledger(folder / "ledger.sqlite")
        try:
            ledger.fill(store, sizes=False)  # by name only: each read checks the size first
            return _build_from(ledger, store, out, stage, cfg, workers, pool, progress, tqdm)
        finally:
            ledger.close()
    finally:
        shutil.rmtree(folder)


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
    tasks = (Task(chunk, cfg, str(stage), threads)
             for chunk in iter(lambda: list(itertools.islice(crops, CHUNK)), []))
    writer = export.Writer(stage, cfg.formats, names, cfg.size, cfg.license, compress=cfg.compress)
    dups = validate.Duplicates(ledger)
    mean = datacard.MeanShape(len(names))
    writer.stream(MANIFEST_STAGE)
    writer.stream(INPUTS).write((",".join(export.INPUT_COLUMNS) + "\n").encode())
    bar = tqdm(total=ledger.count_annotated(), desc="build", unit="crop", disable=not progress)
    size = SizeEstimate(bar.total, stage, cfg)
    # One transaction for the whole run: a commit per chunk wrote out the pages it dirtied
    # each time, and the pages it adds are new, so not journaled.
    with ledger.transaction():
        for task, chunk in run(tasks, store, pool, workers):
            bar.update(len(chunk.crops))
            if progress and (told := size.line(chunk)):
                bar.write(told)
            drop, groups, problems = set(), set(), []
            # Bytes only count for crops without errors: a broken one keeps no name.
            hashed = [i for i, done in enumerate(chunk.crops) if done.digest and not any(
                p.severity == "error" for p in done.problems)]
            dup_of = dict(zip(hashed, dups.see_all(
                [(task.items[i].name, d) for i in hashed if (d := chunk.crops[i].digest)]), strict=True))
            for i, done in enumerate(chunk.crops):
                if done.status:
                    summary.statuses[done.status] = summary.statuses.get(done.status, 0) + 1
                dup = dup_of.get(i)
                if dup:
                    drop.add(i)
                    for rel in done.files:
                        (stage / rel).unlink()
                    problems.append(dup)
                    continue
                problems += done.problems
                if not done.outputs:
                    continue
                summary.crops[done.split] += 1
                summary.synthetic += done.synthetic
                summary.unframed += not done.framed
                state = done.review or "none"
                summary.reviews[state] = summary.reviews.get(state, 0) + 1
                groups.add((done.split, done.group))
                summary.outputs[done.split] += done.outputs
                if done.shape:
                    mean.add(done.shape)
            ledger.add_groups(groups)
            # Problems go to the ledger as found (a store of mostly unlabelled crops has many).
            ledger.add_problems(_rows(problems))
            writer.write(chunk.records(drop))
    bar.close()
    writer.finish(summary.outputs)
    summary.groups = dict.fromkeys(SPLITS, 0) | ledger.group_counts()
    found = (Problem(*row) for row in ledger.problems())
    rep = report_summary("", found, {"crops_in_release": sum(summary.crops.values())})
    rep.pop("store")
    tally(summary, rep["reasons"], cfg)
    with open(stage / "validation.json", "w") as fp:
        write_report(fp, rep, (Problem(*row) for row in ledger.problems()))
        fp.write("\n")
    (stage / "keypoints.png").write_bytes(mean.picture(names))
    summary.placeholder_id = cfg.placeholder_id
    (stage / "dataset-metadata.json").write_text(json.dumps(export.kaggle_metadata(
        title=cfg.title, kaggle_id=cfg.kaggle_id, license_name=cfg.license,
        subtitle=f"Cone crops with {len(names)} keypoints, train/val/test, for FS driverless",
        description=datacard.readme(cfg, summary, names, short=True)), indent=2) + "\n")
    (stage / "README.md").write_text(datacard.readme(cfg, summary, names))
    write_manifest(stage, cfg, summary, names)
    return summary


def _rows(problems: Iterable[Problem]) -> Iterator[tuple[str, str, str]]:
    return ((p.reason, p.key, p.message) for p in problems)


