"""A quick guess of a crop's cone colour from its pixels, to pre-fill the colour field."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image, UnidentifiedImageError


def guess_color(data: bytes) -> str | None:
    """`blue_cone`, `yellow_cone`, `orange_cone` or None when the crop does not say clearly.

    Looks at the middle third of the crop (the cone body, mostly) and votes over its saturated
    pixels by hue. Large orange cones look like orange ones here; the labeler presses C.
    """
    try:
        with Image.open(io.BytesIO(data)) as im:
            im.draft("RGB", (32, 32))  # JPEG: decode at a reduced scale, cheaply
            small = im.convert("RGB").resize((24, 24), Image.Resampling.BILINEAR)
    except (UnidentifiedImageError, OSError, ValueError):
        return None
    px = np.frombuffer(small.crop((6, 4, 18, 22)).tobytes(), np.uint8).reshape(-1, 3) / 255.0
    hue, sat, val = _hsv(px)
    deg = hue * 360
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


def _hsv(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """colorsys.rgb_to_hsv on an (N, 3) array of floats in [0, 1]: the same formulas, at a
    tenth of the cost of a Python loop over the pixels [measured]."""
    r, g, b = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    maxc, minc = rgb.max(axis=1), rgb.min(axis=1)
    span = maxc - minc
    grey = span == 0
    safe = np.where(grey, 1.0, span)
    sat = np.where(grey, 0.0, span / np.where(maxc == 0, 1.0, maxc))
    rc, gc, bc = (maxc - r) / safe, (maxc - g) / safe, (maxc - b) / safe
    hue = np.where(r == maxc, bc - gc, np.where(g == maxc, 2.0 + rc - bc, 4.0 + gc - rc))
    hue = np.where(grey, 0.0, (hue / 6.0) % 1.0)
    return hue, sat, maxc
