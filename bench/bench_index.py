"""Benchmark the annotation index's cold start on the real SeaweedFS S3 server, with and without
the shared snapshot (`index/annotations.jsonl.gz`).

Seeds N annotations (and N/100 stats batches), then times a fresh AnnotationIndex's first refresh:
reading every file, then from the snapshot, then from a snapshot 1% stale. Prints seconds, GETs,
the ratio and the snapshot's size; checks that all three answer the same records. Then times a
warm refresh that finds nothing changed: the listing of every annotation, which is why the app's
labeling requests list `returned/` instead (conedata.labels.returns).

    python bench/bench_index.py [--count 20000]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT)]

from app.index import SNAPSHOT_KEY, AnnotationIndex  # noqa: E402
from conedata import layout, synth  # noqa: E402
from conedata.layout import annotation_key, image_key  # noqa: E402
from conedata.schema import Annotation  # noqa: E402
from conedata.storage import NotFound, S3Store, Store, s3_client  # noqa: E402
from conedata.storage.loopback import CREDENTIALS, seaweedfs  # noqa: E402


class Counting:
    """Counts GETs; can hide the snapshot to time the cold start without one."""

    def __init__(self, inner: Store, *, hide_snapshot: bool = False) -> None:
        self.inner = inner
        self.url = inner.url
        self.hide_snapshot = hide_snapshot
        self.gets = 0
        self._lock = threading.Lock()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def get(self, key: str) -> tuple[bytes, str]:
        with self._lock:
            self.gets += 1
        if self.hide_snapshot and key == SNAPSHOT_KEY:
            raise NotFound(key)
        return self.inner.get(key)


def annotation_bytes(crop: synth.SynthCrop, name: str, labeler: str) -> bytes:
    return Annotation.model_validate({
        "schema_version": 1, "image": image_key(name), "width": crop.width,
        "height": crop.height, "status": "labeled",
        "keypoints": [[round(x, 3), round(y, 3)] for x, y in crop.keypoints],
        "visibility": list(crop.visibility), "color": crop.color, "labeler": labeler,
        "source": crop.source, "updated_at": "2026-12-12T10:00:00Z", "revision": 1,
    }).to_json()


def seed(store: S3Store, n: int) -> list[str]:
    kinds = list(synth.generate(8, seed=1))
    names = [f"b{i:06d}.jpg" for i in range(n)]

    def put(i: int) -> None:
        store.put(annotation_key(names[i]),
                  annotation_bytes(kinds[i % len(kinds)], names[i], f"l{i % 12}"))

    batches = max(n // 100, 1)

    def put_batch(b: int) -> None:
        rows = [{"image": image_key(names[i]), "labeler": f"l{i % 12}",
                 "seconds": 1.0 + (i % 50) / 10, "status": "labeled", "saved_at": 0}
                for i in range(b, n, batches)]
        store.put(f"{layout.STATS}bench-{b:06d}.jsonl",
                  "".join(json.dumps(r) + "\n" for r in rows).encode())

    with ThreadPoolExecutor(64) as pool:
        list(pool.map(put, range(n)))
        list(pool.map(put_batch, range(batches)))
    return names


def cold(store: Store, *, hide_snapshot: bool = False) -> tuple[float, int, Any, Any]:
    """(seconds, GETs, records, progress) of a fresh index's first refresh."""
    counting = Counting(store, hide_snapshot=hide_snapshot)
    index = AnnotationIndex(counting, snapshot_after=10**9)  # time reading, not writing
    t = time.perf_counter()
    index.refresh()
    seconds = time.perf_counter() - t
    return seconds, counting.gets, index.records(), index.progress(0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=20000, help="annotations to seed [20000]")
    args = ap.parse_args()
    os.environ.update(CREDENTIALS)
    os.environ.pop("AWS_ENDPOINT_URL", None)
    with seaweedfs() as endpoint:
        client = s3_client(endpoint, pool_size=64)
        bucket = f"bench-index-{os.getpid()}"
        client.create_bucket(Bucket=bucket)
        store = S3Store(client, bucket, "ds")
        t = time.perf_counter()
        names = seed(store, args.count)
        print(f"[index] seeded {args.count} annotations and {max(args.count // 100, 1)} stats "
              f"batches on SeaweedFS in {time.perf_counter() - t:.1f} s")

        # The cold start without a snapshot; this index then writes one in the background, as a
        # served process does after a refresh that read >= SNAPSHOT_AFTER files.
        counting = Counting(store, hide_snapshot=True)
        writer = AnnotationIndex(counting)
        t = time.perf_counter()
        writer.refresh()
        none_s, none_gets = time.perf_counter() - t, counting.gets
        recs, prog = writer.records(), writer.progress(0)
        t = time.perf_counter()
        writer.wait_snapshot()
        size = len(store.get(SNAPSHOT_KEY)[0])
        print(f"[index] snapshot written in the background ({time.perf_counter() - t:.1f} s "
              f"after the refresh returned): {size / 2**20:.2f} MB")
        snap_s, snap_gets, recs2, prog2 = cold(store)

        kinds = list(synth.generate(8, seed=2))
        stale = names[:: 100]  # 1% of the annotations changed since the snapshot
        with ThreadPoolExecutor(64) as pool:
            list(pool.map(lambda nm: store.put(annotation_key(nm), annotation_bytes(
                kinds[0], nm, "late")), stale))
        stale_s, stale_gets, recs3, _ = cold(store)
        writer.refresh(force=True)  # the long-running process reads the changed files: the truth
        ref3 = writer.records()
        cpu, t = time.process_time(), time.perf_counter()
        writer.refresh(force=True)
        warm_s, warm_cpu = time.perf_counter() - t, time.process_time() - cpu

    same = recs == recs2 and prog == prog2 and recs3 == ref3
    print(f"[index] cold refresh, no snapshot:   {none_s:6.2f} s  {none_gets:6d} GETs")
    print(f"[index] cold refresh, snapshot:      {snap_s:6.2f} s  {snap_gets:6d} GETs  "
          f"({none_s / snap_s:.1f}x faster)")
    print(f"[index] cold refresh, 1% stale:      {stale_s:6.2f} s  {stale_gets:6d} GETs  "
          f"({none_s / stale_s:.1f}x faster)")
    print(f"[index] warm refresh, no change:     {warm_s:6.2f} s  {warm_cpu:6.2f} s CPU in this "
          f"process (every annotation listed)")
    print(f"[index] same records and progress: {'yes' if same else 'NO'}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
