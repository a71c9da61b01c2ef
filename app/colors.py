"""A quick guess of a crop's cone colour from its pixels, to pre-fill the colour field."""

from __future__ import annotations

import cv2
import numpy as np

_REDUCED = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4),
            (2, cv2.IMREAD_REDUCED_COLOR_2))


def guess_color(data: bytes, size: tuple[int, int] | None = None) -> str | None:
    """`blue_cone`, `yellow_cone`, `orange_cone` or None when the crop does not say clearly.

    Looks at the middle third of the crop (the cone body, mostly) and votes over its saturated
    pixels by hue. Large orange cones look like orange ones here; the labeler presses C.
    `size` (width, height), when known, lets a JPEG decode at a reduced scale: OpenCV instead
    of Pillow's draft mode cost a third [measured: 600 -> 200 us a crop].
    """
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
    return best

