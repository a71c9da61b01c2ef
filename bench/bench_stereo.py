"""How fast `conedata demo --stereo` renders: stereo pairs of 1280x720 with ~17 cones, one thread.

Prints frames/s (wall) and CPU seconds per stereo pair for the renderer alone, and for the whole
demo (render, JPEG, detector boxes, truth, crops into a store). Target: one view well under 0.2 s.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from conedata.synth import stereo
from conedata.synth.stereo_demo import write_stereo_demo


def main(frames: int = 12) -> None:
    cv2.setNumThreads(1)
    stereo.render_frame(np.random.default_rng(0))  # warm: the grain tile and noise bank
    cpu, wall, cones = [], [], []
    for i in range(frames):
        t, c = time.perf_counter(), time.process_time()
        f = stereo.render_frame(np.random.default_rng([7, 29, i]))
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - t)
        cones.append(len(f.scene.cones))
    print(f"render: {frames} stereo pairs, {np.mean(cones):.1f} cones a frame: "
          f"{np.median(cpu):.3f} CPU-s per pair (median; {np.median(cpu) / 2:.3f} per view), "
          f"{1 / np.median(wall):.1f} pairs/s wall")
    with tempfile.TemporaryDirectory() as tmp:
        t, c = time.perf_counter(), time.process_time()
        counts = write_stereo_demo(Path(tmp) / "demo", frames, 7, progress=False)
        print(f"demo --stereo: {frames} frames in {time.perf_counter() - t:.2f} s wall, "
              f"{(time.process_time() - c) / frames:.3f} CPU-s per frame ({counts.summary()})")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 12)
