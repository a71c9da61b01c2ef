"""A cone's colour from its six keypoints, as the paper describes: mask the stripe and the body
that the points outline, and classify the masked pixels.

- The stripe is the quadrilateral of points 1-4 (stripe_bottom_left, stripe_top_left,
  stripe_top_right, stripe_bottom_right); the body is the quadrilateral between the base and the
  stripe (points 0, 1, 4, 5). Both are shrunk towards their centre before sampling, so a point a
  pixel off, or the blur of an edge, does not mix the two paints.
- The body's hue (OpenCV HSV of its saturated pixels) votes blue, yellow or orange; the stripe is
  white or black by its luminance against the body's (a ratio, so it holds in sun and shade:
  white over blue or orange is brighter, black over yellow darker).
- An orange cone is large when its stripe's top edge is wide against its base: the large cone's
  keypoints sit on its LOWER stripe, low on a body that tapers less (top width / base width
  0.72-0.77 against 0.49-0.57 for a small cone, in synth/cone.py's crops and the stereo
  renderer's cones); a white band above the stripe (the large cone's second stripe) adds to it.

Probabilities are the body's hue votes, vetoed by a stripe of the wrong paint: a blue body
with a black stripe (or a yellow one with a white stripe) is doubt, and doubt is
`unknown_cone`. Blue (hue ~220°) and yellow (~48°) are far apart, and a confident call needs
80 % of the body's pixels in one band and a stripe that does not contradict it: it never swaps
blue and yellow.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from conedata.schema import CONE_COLORS

CONFIDENT = 0.8  # the top probability a call needs; below it the answer is unknown_cone
SHRINK = 0.2  # each mask's polygon drawn at 80 % of its size about its centre
# Hue bands in degrees (OpenCV float HSV: 0-360): orange wraps round red.
HUES = {"orange": (345.0, 34.0), "yellow": (34.0, 75.0), "blue": (185.0, 265.0)}
MIN_SAT, MIN_VAL = 0.3, 0.15
# Stripe-top width / base width: small cones 0.49 (synth crops) to 0.57 (the stereo renderer's
# FS-simulator cone), large ones 0.72 to 0.77; the threshold sits between the two groups.
LARGE_RATIO = 0.645
MIN_PIXELS = 4


@dataclass(frozen=True)
class ColourEstimate:
    """A colour call: one of CONE_COLORS, its probabilities (summing to 1), and what was seen."""

    color: str
    probabilities: dict[str, float]
    body_pixels: int
    stripe_pixels: int


def _unknown(body: int = 0, stripe: int = 0) -> ColourEstimate:
    probs = {c: 0.0 for c in CONE_COLORS}
    probs["unknown_cone"] = 1.0
    return ColourEstimate("unknown_cone", probs, body, stripe)


def _mask(shape: tuple[int, int], poly: np.ndarray, shrink: float = SHRINK) -> np.ndarray:
    """A boolean mask of `poly` (continuous corner-origin pixels) shrunk about its centroid; the
    whole polygon when the shrunk one covers fewer than MIN_PIXELS pixels."""
    centre = poly.mean(axis=0)
    for s in (shrink, 0.0):
        p = centre + (poly - centre) * (1 - s) - 0.5  # pixel centres sit at +0.5
        m = np.zeros(shape, np.uint8)
        cv2.fillPoly(m, [np.round(p * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
        if int(m.sum()) >= MIN_PIXELS:
            break
    return m.astype(bool)


def masks(shape: tuple[int, int], keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(body, stripe) boolean masks of an image of `shape` (H, W) from six keypoints (6, 2)."""
    kp = np.asarray(keypoints, np.float64)
    return _mask(shape, kp[[0, 1, 4, 5]]), _mask(shape, kp[[1, 2, 3, 4]])


def _sigmoid(x: float) -> float:
    return float(1 / (1 + np.exp(-np.clip(x, -50, 50))))


def _in_band(deg: np.ndarray, band: tuple[float, float]) -> np.ndarray:
    lo, hi = band
    return (deg >= lo) & (deg < hi) if lo < hi else (deg >= lo) | (deg < hi)


def _luma(bgr: np.ndarray) -> float:
    return float(np.median(bgr @ np.array([0.114, 0.587, 0.299]))) + 1.0


def classify(image: np.ndarray, keypoints: np.ndarray) -> ColourEstimate:
    """The colour of the cone whose six keypoints (crop or frame pixels of `image`, BGR uint8)
    are given; `unknown_cone` when the masks hold too few pixels or the evidence disagrees."""
    kp = np.asarray(keypoints, np.float64)
    if kp.shape != (6, 2) or not np.isfinite(kp).all() or image.ndim != 3:
        return _unknown()
    body_m, stripe_m = masks(image.shape[:2], kp)
    body, stripe = image[body_m], image[stripe_m]
    if len(body) < MIN_PIXELS or len(stripe) < MIN_PIXELS:
        return _unknown(len(body), len(stripe))
    hsv = cv2.cvtColor(body.reshape(-1, 1, 3).astype(np.float32) / 255, cv2.COLOR_BGR2HSV)[:, 0]
    strong = (hsv[:, 1] >= MIN_SAT) & (hsv[:, 2] >= MIN_VAL)
    # Votes of the saturated body pixels; doubt gets half a vote, a vote per saturated pixel of
    # no cone hue and a quarter per grey one, so a body of grey pixels says little (a far
    # cone's body of a dozen pixels still does: blue against yellow also needs the stripe).
    votes = {k: float(np.count_nonzero(strong & _in_band(hsv[:, 0], b))) for k, b in HUES.items()}
    doubt = (0.5 + float(np.count_nonzero(strong)) - sum(votes.values())
             + 0.25 * float(np.count_nonzero(~strong)))
    total = sum(votes.values()) + doubt
    hue = {k: v / total for k, v in votes.items()}
    # Stripe against body luminance: log ratio > 0 is a white stripe, < 0 a black one.
    contrast = float(np.log(_luma(stripe) / _luma(body)))
    white, black = _sigmoid((contrast - 0.15) / 0.06), _sigmoid((-contrast - 0.15) / 0.06)
    # The stripe vetoes, it does not vote: a blue or orange body under a black stripe, or a
    # yellow one under a white stripe, is no cone of the rules; a stripe that is neither
    # clearly white nor black (shade, blur, a far cone) leaves the call to the body's hue.
    blue, yellow, orange = hue["blue"] * (1 - black), hue["yellow"] * (1 - white), \
        hue["orange"] * (1 - black)
    large = _large_probability(image, kp, body)
    probs = {"blue_cone": blue, "yellow_cone": yellow, "orange_cone": orange * (1 - large),
             "large_orange_cone": orange * large}
    probs["unknown_cone"] = max(0.0, 1.0 - sum(probs.values()))
    best = max(probs, key=lambda k: probs[k])
    rounded = {k: round(v, 4) for k, v in probs.items()}
    if best == "unknown_cone" or probs[best] < CONFIDENT:
        return ColourEstimate("unknown_cone", rounded, len(body), len(stripe))
    return ColourEstimate(best, rounded, len(body), len(stripe))


def _large_probability(image: np.ndarray, kp: np.ndarray, body: np.ndarray) -> float:
    """How likely an orange cone is a large one: the stripe-top to base width ratio, and a
    white band where a large cone's second stripe would be."""
    base = float(np.linalg.norm(kp[5] - kp[0]))
    top = float(np.linalg.norm(kp[3] - kp[2]))
    if base <= 1e-6:
        return 0.5
    score = (top / base - LARGE_RATIO) / 0.025
    # The band where the upper stripe lies on a large cone: 0.6-0.95 of (stripe top - base)
    # above the stripe top, between the silhouette lines carried on upwards.
    up = (kp[2] + kp[3]) / 2 - (kp[0] + kp[5]) / 2
    left, right = kp[2] - kp[0], kp[3] - kp[5]
    a0, a1 = 1.6, 1.95
    band = np.array([kp[0] + left * a0, kp[0] + left * a1, kp[5] + right * a1, kp[5] + right * a0])
    if np.linalg.norm(up) > 4:
        m = _mask(image.shape[:2], band, shrink=0.3)
        pix = image[m]
        if len(pix) >= MIN_PIXELS:
            contrast = float(np.log(_luma(pix) / _luma(body)))
            score += float(np.clip((contrast - 0.15) / 0.1, -1, 1))
    return _sigmoid(score)
