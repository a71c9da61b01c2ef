"""Benchmark `conedata build` against the codec floor, on a folder and on a real S3 server.

    python bench/bench_build.py [--count 25000] [--big 100000] [--no-s3]

The floor is a bare loop on all cores that only reads, decodes, rotates, resizes, encodes and
writes the same outputs. Peak memory is the largest sum of RSS over the build's process tree,
sampled every 20 ms. Synthetic stores are cached in /tmp between runs.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE.parent / "tests"))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from conedata import synth  # noqa: E402
from conedata.schema import Annotation, annotation_key, image_key  # noqa: E402

CONEDATA = str(Path(sys.executable).parent / "conedata")
FLAGS = ["--size", "80", "--augment-splits", "train,val,test", "--formats", "native",
         "--workers", "0", "--overwrite"]


def cached_store(count: int, seed: int = 0) -> Path:
    """A folder store of `count` labelled synthetic crops (20-300 px), made once."""
    root = Path(f"/tmp/conedata-bench-{count}-{seed}")
    if (root / ".complete").exists():
        return root
    shutil.rmtree(root, ignore_errors=True)
    (root / "cone_img").mkdir(parents=True)
    (root / "annotations").mkdir()
    t = time.perf_counter()
    for crop in synth.generate(count, seed, workers=os.cpu_count() or 1):
        (root / image_key(crop.name)).write_bytes(crop.data)
        ann = Annotation(image=image_key(crop.name), width=crop.width, height=crop.height,
                         keypoints=[(round(x, 3), round(y, 3)) for x, y in crop.keypoints],
                         visibility=crop.visibility, color=crop.color, source=crop.source,
                         labeler="synth")
        (root / annotation_key(crop.name)).write_bytes(ann.to_json())
    (root / ".complete").write_text("ok")
    print(f"  generated {count} crops in {time.perf_counter() - t:.0f} s -> {root}", flush=True)
    return root


def tree_rss(pid: int) -> tuple[int, int]:
    """Sums of RSS and of PSS (shared pages split between sharers) in bytes over a process
    and all its descendants. Forked workers share the parent's libraries, so RSS counts those
    once per process; PSS is the memory the build really occupies."""
    total, pss, todo = 0, 0, [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1]) * 1024
            with open(f"/proc/{p}/smaps_rollup") as f:
                for line in f:
                    if line.startswith("Pss:"):
                        pss += int(line.split()[1]) * 1024
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    todo += [int(c) for c in f.read().split()]
        except (FileNotFoundError, ProcessLookupError, ValueError):
            continue
    return total, pss


def child_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run(cmd: list[str], env: dict[str, str] | None = None) -> tuple[float, list[int], float]:
    """Wall time, peak tree RSS and CPU seconds of a command."""
    cpu = child_cpu()
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env)
    peak = [0, 0]

    def sample() -> None:
        while proc.poll() is None:
            rss, pss = tree_rss(proc.pid)
            peak[0], peak[1] = max(peak[0], rss), max(peak[1], pss)
            time.sleep(0.05)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    out = proc.communicate()[0]
    wall = time.perf_counter() - t
    th.join()
    if proc.returncode:
        raise SystemExit(f"{cmd} failed:\n{out.decode()}")
    return wall, peak, child_cpu() - cpu


def _floor_chunk(args: tuple[str, list[str], str]) -> int:
    """The least work that gives the build's images: decode, one resize with the build's filter
    (area for a 2x+ shrink, else bilinear: augment.resize), the exact rotations, encode, write."""
    root, names, out = args
    cv2.setNumThreads(1)
    params = [cv2.IMWRITE_JPEG_QUALITY, 95]
    n = 0
    for name in names:
        data = (Path(root) / "cone_img" / name).read_bytes()
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        h, w = img.shape[:2]
        shrink = w >= 160 and h >= 160
        small = cv2.resize(img, (80, 80), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        stem = name.rsplit(".", 1)[0]
        for angle, code in ((0, None), (90, cv2.ROTATE_90_CLOCKWISE), (180, cv2.ROTATE_180),
                            (270, cv2.ROTATE_90_COUNTERCLOCKWISE)):
            r = small if code is None else cv2.rotate(small, code)
            (Path(out) / f"{stem}_r{angle:03d}.jpg").write_bytes(cv2.imencode(".jpg", r, params)[1])
            n += 1
    return n


def floor(root: Path, out: Path) -> tuple[float, float]:
    """Wall and CPU seconds of the bare decode/rotate/resize/encode/write loop on all cores."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    cpu = child_cpu()
    t = time.perf_counter()
    names = sorted(os.listdir(root / "cone_img"))
    chunks = [(str(root), names[i:i + 64], str(out)) for i in range(0, len(names), 64)]
    with ProcessPoolExecutor(os.cpu_count()) as pool:
        sum(pool.map(_floor_chunk, chunks))
    wall = time.perf_counter() - t
    cpu = child_cpu() - cpu
    shutil.rmtree(out, ignore_errors=True)
    return wall, cpu


def bench_local(count: int) -> None:
    root = cached_store(count)
    out = Path(f"/tmp/conedata-bench-out-{count}")
    f, fcpu = floor(root, Path(f"/tmp/conedata-bench-floor-{count}"))
    shutil.rmtree(out, ignore_errors=True)
    wall, peak, cpu = run([CONEDATA, "build", "--store", str(root), "--out", str(out), *FLAGS])
    n = json.loads((out / "manifest.json").read_text())["split"]["outputs"]
    print(f"folder store, {count} crops -> {sum(n.values())} images, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"  conedata build   {wall:6.1f} s wall {cpu:6.1f} s CPU   peak memory "
          f"{peak[1] / 2**20:4.0f} MB PSS ({peak[0] / 2**20:.0f} MB summed RSS)")
    print(f"  floor            {f:6.1f} s wall {fcpu:6.1f} s CPU")
    print(f"  ratio            {wall / f:6.2f} wall {cpu / fcpu:6.2f} CPU   "
          "(target <= 1.3, build < 15 s, memory < 400 MB)")
    shutil.rmtree(out, ignore_errors=True)


def bench_s3(count: int) -> None:
    from conedata.filters import bounded_map
    from conedata.storage import s3_client
    from s3servers import CREDENTIALS, seaweedfs

    root = cached_store(count)
    env = {**os.environ, **CREDENTIALS}
    os.environ.update(CREDENTIALS)
    with seaweedfs() as endpoint:
        client = s3_client(endpoint)
        client.create_bucket(Bucket="bench")
        keys = [f"{d}/{n}" for d in ("cone_img", "annotations") for n in sorted(os.listdir(root / d))]
        t = time.perf_counter()
        list(bounded_map(lambda k: client.put_object(Bucket="bench", Key=f"ds/{k}",
                                                     Body=(root / k).read_bytes()), keys, 32))
        print(f"S3 store (SeaweedFS on loopback), {count} crops: upload {time.perf_counter() - t:.1f} s")
        out = Path(f"/tmp/conedata-bench-out-s3-{count}")
        f, fcpu = floor(root, Path(f"/tmp/conedata-bench-floor-{count}"))
        shutil.rmtree(out, ignore_errors=True)
        wall, peak, cpu = run([CONEDATA, "build", "--store", "s3://bench/ds", "--endpoint-url",
                               endpoint, "--out", str(out), *FLAGS], env=env)
        print(f"  conedata build   {wall:6.1f} s wall {cpu:6.1f} s CPU   peak memory "
              f"{peak[1] / 2**20:4.0f} MB PSS ({peak[0] / 2**20:.0f} MB summed RSS; CPU excludes "
              "the S3 server's)")
        print(f"  floor (folder)   {f:6.1f} s wall {fcpu:6.1f} s CPU")
        print(f"  ratio            {wall / f:6.2f} wall")
        shutil.rmtree(out, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--count", type=int, default=25000)
    ap.add_argument("--big", type=int, default=0, help="also run the folder bench at this count")
    ap.add_argument("--no-s3", action="store_true")
    args = ap.parse_args()
    bench_local(args.count)
    if args.big:
        bench_local(args.big)
    if not args.no_s3:
        bench_s3(args.count)


if __name__ == "__main__":
    main()
