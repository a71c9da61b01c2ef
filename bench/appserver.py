"""What the app benchmarks run against: a store of synthetic crops seeded on a folder or on the
real SeaweedFS S3 server, `conedata serve` on it on a free port, and the options and the loop over
stores they share. The load itself is bench/loadgen.py.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT)]

import requests  # noqa: E402

from app.serve import default_threads  # noqa: E402
from conedata import layout, synth  # noqa: E402
from conedata.storage import LocalStore, S3Store, Store, s3_client  # noqa: E402
from conedata.storage.loopback import stop  # noqa: E402

CONEDATA = str(Path(sys.executable).parent / "conedata")
SECRET = "bench-secret-0123456789abcdef0123"


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def crop_names(n: int) -> list[tuple[str, synth.SynthCrop]]:
    kinds = list(synth.generate(8, seed=1))
    return [(f"b{i:06d}.{kinds[i % len(kinds)].name.rsplit('.', 1)[1]}", kinds[i % len(kinds)])
            for i in range(n)]


def seed_local(root: Path, n: int) -> LocalStore:
    folder = root / "cone_img"
    folder.mkdir(parents=True)
    for name, crop in crop_names(n):
        (folder / name).write_bytes(crop.data)  # plain files: the store is a folder
    return LocalStore(root)


def seed_s3(endpoint: str, n: int) -> tuple[S3Store, str]:
    bucket = f"bench-{os.getpid()}-{time.time_ns() % 10**9}"
    client = s3_client(endpoint, pool_size=64)
    client.create_bucket(Bucket=bucket)
    store = S3Store(client, bucket, "ds")
    with ThreadPoolExecutor(64) as pool:
        list(pool.map(lambda it: store.put(layout.image_key(it[0]), it[1].data), crop_names(n)))
    return store, f"s3://{bucket}/ds"


@contextmanager
def server(store_url: str, endpoint: str | None, workers: int = 2, threads: int | None = None,
           tree: str | None = None, extra: tuple[str, ...] = ()) -> Iterator[tuple[str, int]]:
    """`conedata serve --no-auth` on a free port, up and answering; yields (URL, master pid).

    `tree`: serve the code of that checkout (an A/B against an older commit) instead of this one.
    `extra`: more options of `conedata serve` (`--overlap 0.2`, say).
    """
    port = _port()
    threads = threads or default_threads(store_url)
    cmd = [CONEDATA, "serve", "--store", store_url, "--no-auth", "--port", str(port),
           "--workers", str(workers), "--threads", str(threads), *extra]
    print(f"  server: conedata serve, gunicorn, {workers} workers x {threads} threads"
          + (f", code of {tree}" if tree else "") + (f", {' '.join(extra)}" if extra else ""))
    if endpoint:
        cmd += ["--endpoint-url", endpoint]
    log = tempfile.TemporaryFile()  # noqa: SIM115 (closed with the process below)
    env = {**os.environ, "CONEDATA_SECRET_KEY": SECRET}
    if tree:
        env["PYTHONPATH"] = str(Path(tree).resolve())  # ahead of this checkout's editable install
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                requests.get(url + "/api/session", timeout=5)
                break
            except requests.RequestException:  # not up yet, or busy starting
                if proc.poll() is not None or time.monotonic() > deadline:
                    log.seek(0)
                    raise RuntimeError(log.read().decode()[-3000:]) from None
                time.sleep(0.2)
        yield url, proc.pid
    finally:
        stop(proc)
        log.seek(0)
        tail = log.read().decode()
        if "Traceback" in tail:
            print("server log had a traceback:\n" + tail[-3000:])


@dataclass(frozen=True)
class Served:
    """A seeded store and `conedata serve` on it."""

    kind: str  # "local" (a folder) or "s3" (SeaweedFS)
    store: Store
    url: str  # the app's
    pid: int  # gunicorn's master
    endpoint: str | None  # SeaweedFS's


Seed = Callable[[Store, list[tuple[str, synth.SynthCrop]]], None]


@contextmanager
def served(kind: str, crops: int, workers: int = 2, threads: int | None = None,
           tree: str | None = None, extra: tuple[str, ...] = (),
           seed: Seed | None = None) -> Iterator[Served]:
    """`crops` crops on a fresh folder store or SeaweedFS bucket, served; all gone afterwards.

    `seed(store, [(name, crop), ...])` adds to the store before the server starts (labels, gold
    crops)."""
    tmp = Path(tempfile.mkdtemp(prefix="bench-app-"))
    try:
        with ExitStack() as stack:
            t0 = time.monotonic()
            if kind == "local":
                store: Store = seed_local(tmp / "store", crops)
                store_url, endpoint, where = str(tmp / "store"), None, ""
            else:
                from conedata.storage.loopback import seaweedfs

                endpoint = stack.enter_context(seaweedfs())
                store, store_url = seed_s3(endpoint, crops)
                where = " on SeaweedFS"
            if seed is not None:
                seed(store, crop_names(crops))
            print(f"\n[{kind}] seeded {crops} crops{where} in {time.monotonic() - t0:.1f} s")
            url, pid = stack.enter_context(server(store_url, endpoint, workers, threads, tree,
                                                  extra))
            yield Served(kind, store, url, pid, endpoint)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def over_stores(args: argparse.Namespace, bench: Callable[[Served, argparse.Namespace], bool],
                *, workers: int = 2, threads: int | None = None, tree: str | None = None,
                extra: tuple[str, ...] = (), seed: Seed | None = None) -> int:
    """Run `bench` on each of `--stores`, freshly seeded (then `seed`) and served (all of them,
    even after a failure) by `workers` x `threads` of this checkout's code or `tree`'s, with the
    `extra` options of `conedata serve`; the exit code."""
    from conedata.storage.loopback import CREDENTIALS

    os.environ.update(CREDENTIALS)

    def on(kind: str) -> bool:
        with served(kind, args.crops, workers, threads, tree, extra, seed) as srv:
            return bench(srv, args)

    ok = all([on(kind) for kind in args.stores.split(",")])
    return 0 if ok else 1


def arguments(doc: str, *, labelers: int, seconds: float, crops: int) -> argparse.ArgumentParser:
    """The options every app benchmark has, with its defaults."""
    p = argparse.ArgumentParser(description=doc.split("\n")[0])
    p.add_argument("--labelers", type=int, default=labelers)
    p.add_argument("--seconds", type=float, default=seconds,
                   help="the window, from when every labeler is logged in")
    p.add_argument("--crops", type=int, default=crops)
    p.add_argument("--stores", default="local,s3")
    return p


def s3_server_pids(endpoint: str | None) -> list[int]:
    """The `weed` process serving `endpoint` (found by its S3 port), if any."""
    if not endpoint:
        return []
    flag = f"-s3.port={endpoint.rsplit(':', 1)[1]}".encode()
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                if flag in Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0"):
                    pids.append(int(entry))
            except OSError:
                continue
    return pids


def tree_cpu(pids: list[int]) -> float:
    """CPU seconds (user + system) of these processes and all their descendants."""
    total, todo, tick = 0.0, list(pids), os.sysconf("SC_CLK_TCK")
    while todo:
        pid = todo.pop()
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick
            for task in os.listdir(f"/proc/{pid}/task"):
                todo += [int(c) for c in Path(f"/proc/{pid}/task/{task}/children").read_text().split()]
        except (FileNotFoundError, ProcessLookupError, ValueError):
            continue
    return total
