"""How fast synthetic crops are made: 1000 crops on one core and on all cores (target < 10 s)."""

from __future__ import annotations

import os
import time

from conedata import synth


def timed(workers: int, count: int = 1000) -> float:
    t = time.perf_counter()
    n = sum(1 for _ in synth.generate(count, seed=7, workers=workers))
    assert n == count
    return time.perf_counter() - t


def main() -> None:
    cores = os.cpu_count() or 1
    one = timed(1)
    all_ = timed(cores)
    print(f"synth 1000 crops: 1 core {one:.2f} s, {cores} cores {all_:.2f} s "
          f"(speed-up {one / all_:.2f}x; target < 10 s)")


if __name__ == "__main__":
    main()
