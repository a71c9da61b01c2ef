"""`kill -9` of a real `conedata build` at each step: its workers die with it, --out always
holds a whole release (the earlier one or the new one), and the next build finishes the swap
and cleans up what the dead one left."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner
from pipeline_data import good_store
from test_build import digests

from cli import main
from conedata.build import BuildConfig, build
from conedata.storage import LocalStore

# Runs the CLI with one step replaced by a SIGKILL of the build's own process at that step.
KILLER = r'''
import os, signal, sys

point, pids_file = sys.argv[1], sys.argv[2]
sys.argv = ["conedata", *sys.argv[3:]]
from conedata import export
from conedata.build import pipeline, staging

pipeline.CHUNK = 4  # several chunks from a small store


def children():
    me = str(os.getpid())
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[1] == me:
                    found.append(int(pid))
        except OSError:
            pass
    return found


def die():
    with open(pids_file, "w") as f:
        f.write(" ".join(map(str, children())))
    os.kill(os.getpid(), signal.SIGKILL)


def wrap(owner, name, before, after=False):
    """Kill at the call of owner.name for which before(n, args) holds, or after the first."""
    real = getattr(owner, name)
    calls = []

    def step(*args, **kwargs):
        calls.append(1)
        if before(len(calls), args):
            die()
        result = real(*args, **kwargs)
        if after:
            die()
        return result

    setattr(owner, name, step)


if point == "chunks":  # the second chunk's records: workers busy with the ones after it
    wrap(export.Writer, "write", lambda n, args: n == 2)
elif point == "zip":  # half way through writing the archive
    real_zip = export.write_zip

    def half_zip(root, target, files):
        real_zip(root, target, files[: len(files) // 2])
        die()

    export.write_zip = half_zip
elif point == "before-exchange":
    wrap(staging, "_exchange", lambda n, args: True)
elif point == "after-exchange":  # the earlier release at <out>.partial, the new zip not in place
    wrap(staging, "_exchange", lambda n, args: False, after=True)

import cli

cli.main()
'''

OLD = ["--size", "32", "--formats", "native,yolo", "--kaggle-id", "team/cone-keypoints",
       "--archive", "zip"]
NEW = ["--size", "40", "--formats", "native,yolo", "--kaggle-id", "team/cone-keypoints",
       "--archive", "zip", "--workers", "2"]


def whole_release(out: Path) -> int:
    """The size of the release at `out`, after checking it holds every file its manifest
    lists with those bytes, and nothing else."""
    man = json.loads((out / "manifest.json").read_text())
    on_disk = digests(out)
    assert set(on_disk) - {"manifest.json"} == set(man["files"])
    assert all(on_disk[rel] == info["sha256"] for rel, info in man["files"].items())
    return int(man["config"]["size"])


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> tuple[Path, Path]:
    """A store and the release the NEW settings make of it, built undisturbed."""
    root = tmp_path_factory.mktemp("killed")
    store = LocalStore(root / "store")
    good_store(store, 24)
    cfg = BuildConfig.load(None, **{a[2:].replace("-", "_"): b for a, b in zip(
        NEW[::2], NEW[1::2], strict=True) if a != "--workers"})
    build(store, root / "ref", cfg, workers=2)
    return root / "store", root / "ref"


@pytest.mark.parametrize(("point", "earlier"), [
    ("chunks", True), ("chunks", False), ("zip", True), ("zip", False),
    ("before-exchange", True), ("after-exchange", True),
])
def test_a_build_killed_at_any_step_leaves_a_release_and_the_next_one_finishes(
        reference, tmp_path, point, earlier) -> None:
    store, ref = reference
    out = tmp_path / "out"
    if earlier:
        res = CliRunner().invoke(main, ["build", "--store", str(store), "--out", str(out), *OLD])
        assert res.exit_code == 0, res.output
    pids = tmp_path / "pids"
    args = ["build", "--store", str(store), "--out", str(out), *NEW, "--overwrite"]
    run = subprocess.run([sys.executable, "-c", KILLER, point, str(pids), *args],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == -9, run.stderr
    workers = [int(p) for p in pids.read_text().split()]
    if point == "chunks":
        assert len(workers) == 2  # the pool was running
    deadline = time.monotonic() + 10
    while any(map(alive, workers)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [p for p in workers if alive(p)], "workers outlived the killed build"
    # At the kill: the earlier release, or the new one once the swap was done, whole.
    if earlier:
        assert whole_release(out) == (40 if point == "after-exchange" else 32)
    else:
        assert not out.exists()
    left = sorted(p.name for p in tmp_path.iterdir())
    assert any(n.startswith((".out.", "out.")) and n != "out.zip" for n in left), left
    res = CliRunner().invoke(main, ["build", "--store", str(store), "--out", str(out), *NEW,
                                    *(["--overwrite"] if earlier else [])])
    assert res.exit_code == 0, res.output
    assert digests(out) == digests(ref)
    assert (tmp_path / "out.zip").read_bytes() == ref.with_name("ref.zip").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "out.zip", "pids"]


def test_a_second_build_of_the_same_release_meanwhile_is_refused(reference, tmp_path) -> None:
    import fcntl

    store, _ = reference
    lock = tmp_path / ".out.lock"
    fd = os.open(lock, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)  # as a running build of out holds it
    try:
        res = CliRunner().invoke(main, ["build", "--store", str(store), "--out",
                                        str(tmp_path / "out"), "--size", "32"])
        assert res.exit_code == 2 and "another build is writing" in res.output, res.output
    finally:
        os.close(fd)
    assert not (tmp_path / "out").exists()


AFTER_OPENCV = """
import sys, cv2, numpy as np
from conedata.build import BuildConfig, build
from conedata.storage import LocalStore
img = np.random.default_rng(0).integers(0, 255, (1500, 1500, 3), np.uint8)
for _ in range(3):  # OpenCV's thread pool is up and busy in this process before the fork
    cv2.GaussianBlur(img, (31, 31), 5)
build(LocalStore(sys.argv[1]), sys.argv[2], BuildConfig(), workers=2)
print(cv2.getNumThreads())
"""


def test_a_build_with_workers_after_opencv_ran_threads_does_not_hang(tmp_path) -> None:
    """A process that ran OpenCV in parallel (a notebook, a localization) then builds with
    workers: its forked workers once hung on OpenCV's thread pool."""
    good_store(LocalStore(tmp_path / "store"), count=12)
    done = subprocess.run([sys.executable, "-c", AFTER_OPENCV, str(tmp_path / "store"),
                           str(tmp_path / "rel")], capture_output=True, text=True, timeout=90)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "rel" / "manifest.json").is_file()
    assert int(done.stdout.split()[-1]) > 1  # the parent's own threads are given back
