"""Benchmark `conedata build` against the codec floor, on a folder and on a real S3 server.

    python bench/bench_build.py [--count 25000] [--repeats 5] [--big 100000 | --big 0] [--no-s3]

Two floors, each a bare loop on all cores: the strict one does the least work that gives the
build's very images (decode, one resize with the build's filter, the exact rotations, encode,
write; checked byte-identical on a sample), the literal one the issue's wording (rotate the full
crop, then resize each output). Floors and build run one after the other five times (three at --big) on a
settled disk; the ratio is the median over those repeats (the best of each is printed too).
Peak memory is the largest sum of PSS over the build's process tree, sampled every 50 ms in
one extra run. With --big, also the peak memory of a build of a store with a tenth of its
images labelled (the rest are problems in the report). On S3, the floor is the same loop
over images read from the S3 server the way the build reads them. Synthetic stores are cached
in /tmp between runs.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from appserver import s3_server_pids, tree_cpu  # noqa: E402
from floor import folder_chunk  # noqa: E402

from conedata import synth  # noqa: E402
from conedata.layout import annotation_key, image_key  # noqa: E402
from conedata.schema import Annotation  # noqa: E402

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


def run(cmd: list[str], env: dict[str, str] | None = None, *,
        sample: bool = True) -> tuple[float, list[int], float]:
    """Wall time, peak tree RSS/PSS (if sampled) and CPU seconds of a command. Sampling reads
    /proc/*/smaps_rollup, which stalls the build a little, so timed runs go unsampled."""
    cpu = child_cpu()
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env)
    peak = [0, 0]

    def sampler() -> None:
        while sample and proc.poll() is None:
            rss, pss = tree_rss(proc.pid)
            peak[0], peak[1] = max(peak[0], rss), max(peak[1], pss)
            time.sleep(0.05)

    th = threading.Thread(target=sampler, daemon=True)
    th.start()
    out = proc.communicate()[0]
    wall = time.perf_counter() - t
    th.join()
    if proc.returncode:
        raise SystemExit(f"{cmd} failed:\n{out.decode()}")
    return wall, peak, child_cpu() - cpu


def floor(root: Path, out: Path, literal: bool = False, s3: str | None = None) -> tuple[float, float]:
    """Wall and CPU seconds of bench/floor.py (the bare decode/rotate/resize/encode/write loop
    on all cores), a program started like `conedata build`."""
    cmd = [sys.executable, str(HERE / "floor.py"), str(root), str(out)]
    cmd += ["--literal"] if literal else []
    cmd += ["--s3", s3] if s3 else []
    wall, _, cpu = run(cmd, sample=False)
    shutil.rmtree(out, ignore_errors=True)
    return wall, cpu


def _same_images(release: Path, floor_out: Path, root: Path, sample: int = 200) -> str:
    """Whether the floor wrote the build's very bytes, on a sample of outputs."""
    by_name = {p.name: p for p in release.glob("native/*/images/*.jpg")}
    names = sorted(by_name)[:: max(1, len(by_name) // sample)]
    floor_out.mkdir(parents=True, exist_ok=True)
    stems = sorted({n.rsplit("_r", 1)[0] for n in names})
    crops = {n.rsplit(".", 1)[0]: n for n in os.listdir(root / "cone_img")}
    folder_chunk((str(root), [crops[s] for s in stems], str(floor_out), False))
    equal = sum((floor_out / n).read_bytes() == by_name[n].read_bytes() for n in names)
    shutil.rmtree(floor_out, ignore_errors=True)
    return f"{equal}/{len(names)} sampled images byte-identical to the build's"


def warm(root: Path) -> None:
    """Read every file of the store, so that no timed run reads from the disk: the floor never
    reads the annotations, and a build that found them evicted from the page cache took 2 s
    longer [measured: 10.1 against 8.1 s], which made the first repeat the outlier."""
    for folder in ("cone_img", "annotations"):
        for name in os.listdir(root / folder):
            (root / folder / name).read_bytes()


def settle(*trees: Path) -> None:
    """Delete earlier outputs and let the disk finish with them before the next timed run:
    removing 100,000 files leaves journal and discard work behind (this disk is mounted with
    `discard`), which slowed whichever run came next."""
    for tree in trees:
        shutil.rmtree(tree, ignore_errors=True)
    os.sync()
    time.sleep(2)


def bench_local(count: int, repeats: int) -> None:
    """Build and both floors, one right after the other, `repeats` times. The ratio printed is
    the median over the repeats of each build against its own floors: this machine's speed
    drifts by a third from minute to minute, and a best build against a best floor can pair
    a quiet minute with a busy one. The best of each is printed too."""
    root = cached_store(count)
    out = Path(f"/tmp/conedata-bench-out-{count}")
    floor_out = Path(f"/tmp/conedata-bench-floor-{count}")
    builds, floors, literals = [], [], []
    for _ in range(repeats):
        # The strict floor right before its build: runs a minute apart differ more than runs
        # side by side, and the ratio pairs these two.
        settle(out, floor_out)
        warm(root)
        literals.append(floor(root, floor_out, literal=True))
        settle(floor_out)
        floors.append(floor(root, floor_out))
        settle(floor_out)
        builds.append(run([CONEDATA, "build", "--store", str(root), "--out", str(out), *FLAGS],
                          sample=False))
    wall, _, cpu = min(builds)
    settle(out)
    warm(root)
    _, peak, _ = run([CONEDATA, "build", "--store", str(root), "--out", str(out), *FLAGS])
    (f, fcpu), (lit, lcpu) = min(floors), min(literals)
    same = _same_images(out, floor_out, root)
    n = json.loads((out / "manifest.json").read_text())["split"]["outputs"]

    def ratios(against: list[tuple[float, float]]) -> tuple[float, float, str]:
        walls = [b[0] / a[0] for a, b in zip(against, builds, strict=True)]
        cpus = [b[2] / a[1] for a, b in zip(against, builds, strict=True)]
        return (statistics.median(walls), statistics.median(cpus),
                ", ".join(f"{x:.2f}" for x in walls))

    rw, rc, each = ratios(floors)
    lw, lc, leach = ratios(literals)
    print(f"folder store, {count} crops -> {sum(n.values())} images, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f}, {repeats} repeats")
    print(f"  conedata build   {wall:6.1f} s wall {cpu:6.1f} s CPU   (best; all runs "
          + ", ".join(f"{b[0]:.1f}" for b in builds) + ")")
    print(f"  peak memory      {peak[1] / 2**20:6.0f} MB PSS ({peak[0] / 2**20:.0f} MB summed RSS, "
          "one more run, sampled every 50 ms)")
    print(f"  floor            {f:6.1f} s wall {fcpu:6.1f} s CPU   (best; one resize, then "
          f"rotations: {same}; all runs " + ", ".join(f"{x[0]:.1f}" for x in floors) + ")")
    print(f"  ratio            {rw:6.2f} wall {rc:6.2f} CPU   (median of the repeats, each build "
          f"against the floor just before it: {each}; target <= 1.3, build < 15 s, "
          "memory < 400 MB)")
    print(f"  literal floor    {lit:6.1f} s wall {lcpu:6.1f} s CPU   (best; rotate, then resize "
          f"each: median ratio {lw:.2f} wall {lc:.2f} CPU, repeats {leach})")
    shutil.rmtree(out, ignore_errors=True)


def bench_unlabelled(count: int, labelled: int) -> None:
    """Peak memory of a build of a store where most images are not labelled yet (each one is
    a problem in the report), made of hard links to the cached store's files."""
    full = cached_store(count)
    root = Path(f"/tmp/conedata-bench-{count}-{labelled}-labelled")
    if not (root / ".complete").exists():
        shutil.rmtree(root, ignore_errors=True)
        shutil.copytree(full / "cone_img", root / "cone_img", copy_function=os.link)
        (root / "annotations").mkdir()
        for name in sorted(os.listdir(full / "annotations"))[:labelled]:
            os.link(full / "annotations" / name, root / "annotations" / name)
        (root / ".complete").write_text("ok")
    out = Path(f"/tmp/conedata-bench-out-unlabelled-{count}")
    settle(out)
    wall, peak, cpu = run([CONEDATA, "build", "--store", str(root), "--out", str(out), *FLAGS])
    report = json.loads((out / "validation.json").read_text())
    print(f"folder store, {count} images, {labelled} labelled "
          f"({report['reasons']['unlabelled']['count']} unlabelled problems in the report)")
    print(f"  conedata build   {wall:6.1f} s wall {cpu:6.1f} s CPU   peak memory "
          f"{peak[1] / 2**20:4.0f} MB PSS ({peak[0] / 2**20:.0f} MB summed RSS)")
    shutil.rmtree(out, ignore_errors=True)


def bench_s3(count: int) -> None:
    from conedata.pool import bounded_map
    from conedata.storage import s3_client
    from conedata.storage.loopback import CREDENTIALS, seaweedfs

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
        floor_out = Path(f"/tmp/conedata-bench-floor-{count}")
        settle(out, floor_out)
        weed = s3_server_pids(endpoint)
        before = tree_cpu(weed)
        f, fcpu = floor(root, floor_out, s3=endpoint)
        s3_floor, before = tree_cpu(weed) - before, tree_cpu(weed)
        settle(floor_out)
        wall, peak, cpu = run([CONEDATA, "build", "--store", "s3://bench/ds", "--endpoint-url",
                               endpoint, "--out", str(out), *FLAGS], env=env)
        s3_build = tree_cpu(weed) - before
        print(f"  conedata build   {wall:6.1f} s wall {cpu:6.1f} s CPU   peak memory "
              f"{peak[1] / 2**20:4.0f} MB PSS ({peak[0] / 2**20:.0f} MB summed RSS); the S3 "
              f"server {s3_build:.1f} s CPU")
        print(f"  floor (S3)       {f:6.1f} s wall {fcpu:6.1f} s CPU   (the folder floor's loop, "
              f"each image read from the S3 server as the build reads it); the S3 server "
              f"{s3_floor:.1f} s CPU")
        print(f"  ratio            {wall / f:6.2f} wall {cpu / fcpu:6.2f} CPU   (the build reads "
              "two objects per crop, the annotation too)")
        shutil.rmtree(out, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--count", type=int, default=25000)
    ap.add_argument("--big", type=int, default=100_000,
                    help="also run the folder bench at this count (0: skip)")
    ap.add_argument("--no-s3", action="store_true")
    # Repeats of one pair differ by up to a sixth on this shared machine [measured]: five
    # give a median that one busy minute cannot move; three at --big, where a repeat is 90 s.
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    bench_local(args.count, args.repeats)
    if args.big:
        bench_local(args.big, 3)
        bench_unlabelled(args.big, args.big // 10)
    if not args.no_s3:
        bench_s3(args.count)


if __name__ == "__main__":
    main()
