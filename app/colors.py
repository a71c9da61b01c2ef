"""A quick guess of a crop's cone colour from its pixels, to pre-fill the colour field: from the
stripe and body a model's keypoints outline (conedata.colour) where the crop has a prediction,
else from the middle third of the crop."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

_REDUCED = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4),
            (2, cv2.IMREAD_REDUCED_COLOR_2))


def guess_color(data: bytes, size: tuple[int, int] | None = None,
                keypoints: Sequence[Sequence[float]] | None = None) -> str | None:
    """`blue_cone`, `yellow_cone`, `orange_cone`, `large_orange_cone` or None when the crop
    does not say clearly.

    Looks at the middle third of the crop (the cone body, mostly) and votes over its saturated
    pixels by hue; an orange cone is told large or small by the height of its white stripe.
    `size` (width, height), when known, lets a JPEG decode at a reduced scale: OpenCV, cheaper
    than Pillow's draft mode. `keypoints`, a prediction's six points in crop pixels, make it
    conedata.colour's call when that is confident (it never swaps blue and yellow).
    """
    if keypoints is not None and len(keypoints) == 6:
        found = _from_keypoints(data, keypoints)
        if found is not None:
            return found
    flag = cv2.IMREAD_COLOR
    if size is not None:
        flag = next((f for r, f in _REDUCED if min(size) // r >= 32), flag)
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    except cv2.error:
        return None
    if img is None or img.ndim != 3:
        return None
    small = cv2.resize(img, (24, 24), interpolation=cv2.INTER_AREA)
    # The middle third, as OpenCV's float HSV: hue in degrees, saturation and value in [0, 1].
    hsv = cv2.cvtColor(small[4:22, 6:18].astype(np.float32) / 255, cv2.COLOR_BGR2HSV)
    deg, sat, val = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    strong = (sat >= 0.35) & (val >= 0.25)
    votes = {
        "blue_cone": int(np.count_nonzero(strong & (deg >= 190) & (deg <= 260))),
        "yellow_cone": int(np.count_nonzero(strong & (deg >= 40) & (deg < 70))),
        "orange_cone": int(np.count_nonzero(strong & ((deg < 40) | (deg >= 345)))),
    }
    best = max(votes, key=lambda k: votes[k])
    total = sum(votes.values())
    if total < 10 or votes[best] < 0.6 * total:
        return None
    if best == "orange_cone":
        return _orange_kind(img)
    return best


def _from_keypoints(data: bytes, keypoints: Sequence[Sequence[float]]) -> str | None:
    """conedata.colour's confident call on the full-size crop, or None."""
    from conedata import colour

    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:
        return None
    if img is None or img.ndim != 3:
        return None
    got = colour.classify(img, np.asarray(keypoints, np.float64))
    return None if got.color == "unknown_cone" else got.color


def _orange_kind(img: np.ndarray) -> str | None:
    """`large_orange_cone` or `orange_cone` by where the white stripe sits; None if unclear.

    A small cone is white from 0.45 to 0.70 of its height, a large one from 0.27 to 0.43 (and
    again higher up): compare the whiteness of the centre column in those two bands.
    """
    small = cv2.resize(img, (12, 48), interpolation=cv2.INTER_AREA)
    hsv = cv2.cvtColor(small[:, 4:8].astype(np.float32) / 255, cv2.COLOR_BGR2HSV)
    white = ((hsv[..., 1] < 0.3) & (hsv[..., 2] > 0.55)).mean(axis=1)  # per row, top first
    up = 1 - (np.arange(len(white)) + 0.5) / len(white)  # height above the crop bottom
    large_band = float(white[(up > 0.29) & (up < 0.41)].mean())
    small_band = float(white[(up > 0.47) & (up < 0.56)].mean())
    if large_band - small_band > 0.4:
        return "large_orange_cone"
    if large_band - small_band < -0.4:
        return "orange_cone"
    return None

