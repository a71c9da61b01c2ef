"""The baselines the paper compares with, on the same boxes: box-centre disparity, SIFT + FLANN.

- Box centre: the disparity between the centre of the left box and the centre of its right box,
  the right box being the left one moved by the matcher's whole-pixel peak (boxes are whole
  pixels): what a stereo pipeline without keypoints gets from its boxes.
- SIFT + FLANN (OpenCV): SIFT keypoints in the left box and in the right frame's strip of the
  same rows, FLANN's KD-tree nearest two, Lowe's ratio test, matches kept within a pixel and a
  half of the same row and inside the calibration's disparity range, median disparity. Small
  boxes are scaled up to MIN_SIFT_PX high first (SIFT finds next to nothing in a 20 px cone),
  which is fairer to it than the paper's plain run. Fewer than MIN_MATCHES matches: a failure.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from conedata.localize.estimate import Disparity
from conedata.localize.match import Match

RATIO = 0.75
ROW_PX = 1.5
MIN_MATCHES = 3
MIN_SIFT_PX = 96
BOX_SIGMA = 0.5  # px: a whole-pixel box centre, ±0.5 px of rounding and a bit of peak error

def box_disparity(box: tuple[float, float, float, float], match: Match) -> Disparity:
    """The box-centre estimate: the left box's centre, the whole-pixel disparity of its match."""
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    return Disparity(float(match.whole), BOX_SIGMA, (cx, cy), 0.5, (), 1)


def sift_disparity(left: np.ndarray, right: np.ndarray, box: tuple[float, float, float, float],
                   dmin: int, dmax: int) -> Disparity | None:
    """The SIFT + FLANN estimate for a left box (grey frames); None when it fails."""
    sift = cv2.SIFT_create()  # type: ignore[attr-defined]
    flann = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 32})
    h, w = left.shape[:2]
    x0, y0 = max(0, math.floor(box[0])), max(0, math.floor(box[1]))
    x1, y1 = min(w, math.ceil(box[2])), min(h, math.ceil(box[3]))
    s0, s1 = max(0, x0 - dmax), min(w, x1 - dmin)
    if x1 - x0 < 4 or y1 - y0 < 4 or s1 <= s0:
        return None
    k = max(1.0, MIN_SIFT_PX / (y1 - y0))
    a = cv2.resize(left[y0:y1, x0:x1], None, fx=k, fy=k, interpolation=cv2.INTER_CUBIC)
    b = cv2.resize(right[y0:y1, s0:s1], None, fx=k, fy=k, interpolation=cv2.INTER_CUBIC)
    ka, da = sift.detectAndCompute(a, None)
    kb, db = sift.detectAndCompute(b, None)
    if da is None or db is None or len(ka) < 2 or len(kb) < 2:
        return None
    disp = []
    for pair in flann.knnMatch(da, db, k=2):
        if len(pair) < 2 or pair[0].distance >= RATIO * pair[1].distance:
            continue
        pa, pb = ka[pair[0].queryIdx].pt, kb[pair[0].trainIdx].pt
        # Back to frame pixels (cv2 keypoints are pixel-centre based, both scaled alike).
        xa, ya = (pa[0] + 0.5) / k + x0, (pa[1] + 0.5) / k + y0
        xb, yb = (pb[0] + 0.5) / k + s0, (pb[1] + 0.5) / k + y0
        d = xa - xb
        if abs(ya - yb) <= ROW_PX and dmin <= d <= dmax:
            disp.append((d, xa, ya))
    if len(disp) < MIN_MATCHES:
        return None
    arr = np.array(disp)
    med = float(np.median(arr[:, 0]))
    mad = 1.4826 * float(np.median(np.abs(arr[:, 0] - med)))
    sigma = max(0.1, 1.2533 * mad / math.sqrt(len(arr)))  # σ of a median
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    return Disparity(med, sigma, (cx, cy), 0.5, (), len(arr))
