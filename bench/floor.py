"""The codec floor of `conedata build`: decode, resize, rotate, encode and write, on all cores.

    python bench/floor.py ROOT OUT [--literal]          # images from the folder store ROOT
    python bench/floor.py - OUT --s3 ENDPOINT           # from s3://bench/ds on ENDPOINT

A program of its own, started the way `conedata build` is, so that both are timed from a bare
interpreter (its imports included). The strict floor does the least work that gives the build's
very images: decode, one resize with the build's filter (area for a 2x+ shrink, else bilinear:
augment.resize), the exact rotations, encode, write. `--literal` is the floor in the issue's
words instead: each output rotated from the full crop, then resized (four bilinear resizes).
From S3, each image is read the way the build reads it (the store's client, 16 reads at once
per process).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROTATE = ((0, None), (90, cv2.ROTATE_90_CLOCKWISE), (180, cv2.ROTATE_180),
          (270, cv2.ROTATE_90_COUNTERCLOCKWISE))
CHUNK = 64
_S3: tuple[Any, ThreadPoolExecutor] | None = None  # an S3 worker's store and reader threads


def floor_images(images: Iterable[tuple[str, bytes]], out: str, literal: bool = False) -> int:
    """Write the four rotations of each (name, bytes); the number of files written."""
    cv2.setNumThreads(1)
    params = [cv2.IMWRITE_JPEG_QUALITY, 95]
    n = 0
    for name, data in images:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if not literal:
            h, w = img.shape[:2]
            shrink = w >= 160 and h >= 160
            img = cv2.resize(img, (80, 80),
                             interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        stem = name.rsplit(".", 1)[0]
        for angle, code in ROTATE:
            r = img if code is None else cv2.rotate(img, code)
            if literal:
                r = cv2.resize(r, (80, 80), interpolation=cv2.INTER_LINEAR)
            (Path(out) / f"{stem}_r{angle:03d}.jpg").write_bytes(cv2.imencode(".jpg", r, params)[1])
            n += 1
    return n


def folder_chunk(args: tuple[str, list[str], str, bool]) -> int:
    root, names, out, literal = args
    return floor_images(((n, (Path(root) / "cone_img" / n).read_bytes()) for n in names), out,
                        literal)


def _s3_init(endpoint: str) -> None:
    global _S3
    from conedata.storage import S3Store, s3_client

    _S3 = S3Store(s3_client(endpoint), "bench", "ds"), ThreadPoolExecutor(16)


def s3_chunk(args: tuple[list[str], str]) -> int:
    names, out = args
    assert _S3 is not None
    store, threads = _S3
    return floor_images(zip(names, threads.map(lambda n: store.read(f"cone_img/{n}"), names),
                            strict=True), out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("root", help="folder store, or - with --s3")
    ap.add_argument("out")
    ap.add_argument("--literal", action="store_true")
    ap.add_argument("--s3", metavar="ENDPOINT")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    workers = os.cpu_count() or 1
    if args.s3:
        sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
        from conedata.storage import S3Store, s3_client

        store = S3Store(s3_client(args.s3), "bench", "ds")
        names = [k[len("cone_img/"):] for k in store.list("cone_img/")]
        chunks: list[Any] = [(names[i:i + CHUNK], args.out) for i in range(0, len(names), CHUNK)]
        with ProcessPoolExecutor(workers, initializer=_s3_init, initargs=(args.s3,)) as pool:
            n = sum(pool.map(s3_chunk, chunks))
    else:
        names = sorted(os.listdir(Path(args.root) / "cone_img"))
        chunks = [(args.root, names[i:i + CHUNK], args.out, args.literal)
                  for i in range(0, len(names), CHUNK)]
        with ProcessPoolExecutor(workers) as pool:
            n = sum(pool.map(folder_chunk, chunks))
    print(n)
    return 0


if __name__ == "__main__":
    sys.exit(main())
