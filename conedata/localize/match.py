"""The right view's box of a left box: normalised cross-correlation along the epipolar rows.

Rectified frames share rows, so the left box's patch only has to slide along the same rows of
the right frame, over the disparities the calibration allows (0 to fx·T / MIN_DEPTH px).
cv2.matchTemplate with TM_CCOEFF_NORMED scores every offset (mean- and contrast-normalised, so
a darker right sensor or a shadow does not move the peak); a parabola through the peak and its
two neighbours gives the sub-pixel disparity. Why this and not features: a cone of 20 px has
too few SIFT keypoints to match (the SIFT baseline's failures show it), while the whole patch
always correlates; and the matcher only has to place the right crop, the keypoints refine it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from conedata.calib import StereoCamera

MIN_DEPTH = 1.0  # m: the nearest cone searched for (63.6 px of disparity on the ZED2 at HD)
MIN_PATCH = 4  # px on each side


@dataclass(frozen=True)
class Match:
    """The disparity of a left box in the right frame (px), its whole-pixel peak and score."""

    disparity: float
    whole: int
    score: float


def disparity_range(camera: StereoCamera, min_depth: float = MIN_DEPTH) -> tuple[int, int]:
    """(smallest, largest) whole-pixel disparity searched."""
    return 0, int(math.ceil(camera.fx * camera.baseline / min_depth))


def match_box(left: np.ndarray, right: np.ndarray, box: tuple[float, float, float, float],
              dmin: int, dmax: int) -> Match | None:
    """The box's disparity: `left`, `right` grey frames (uint8, rectified), `box` (x0, y0, x1, y1)
    in continuous left-frame pixels; None when the box is too small or has no room to slide."""
    h, w = left.shape[:2]
    x0, y0 = max(0, math.ceil(box[0])), max(0, math.ceil(box[1]))
    x1, y1 = min(w, math.floor(box[2])), min(h, math.floor(box[3]))
    if x1 - x0 < MIN_PATCH or y1 - y0 < MIN_PATCH:
        return None
    patch = left[y0:y1, x0:x1]
    s0, s1 = max(0, x0 - dmax), min(w, x1 - dmin)  # the strip the patch may slide in
    if s1 - s0 < x1 - x0:
        return None
    scores = cv2.matchTemplate(right[y0:y1, s0:s1], patch, cv2.TM_CCOEFF_NORMED)[0]
    scores = np.nan_to_num(scores, nan=-1.0)
    j = int(np.argmax(scores))
    offset = 0.0
    if 0 < j < len(scores) - 1:
        a, b, c = scores[j - 1], scores[j], scores[j + 1]
        den = a - 2 * b + c
        if den < 0:
            offset = float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))
    whole = x0 - (s0 + j)
    return Match(float(whole - offset), whole, float(scores[j]))

