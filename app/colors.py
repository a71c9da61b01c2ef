"""A quick guess of a crop's cone colour from its pixels, to pre-fill the colour field."""

from __future__ import annotations

import colorsys
import io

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
    votes = {"blue_cone": 0, "yellow_cone": 0, "orange_cone": 0}
    raw = small.crop((6, 4, 18, 22)).tobytes()
    for i in range(0, len(raw), 3):
        r, g, b = raw[i], raw[i + 1], raw[i + 2]
        h, s, v = colorsys.rgb_to_hsv(r / 255, g / 255, b / 255)
        if s < 0.35 or v < 0.25:
            continue
        deg = h * 360
        if 190 <= deg <= 260:
            votes["blue_cone"] += 1
        elif 40 <= deg < 70:
            votes["yellow_cone"] += 1
        elif deg < 40 or deg >= 345:
            votes["orange_cone"] += 1
    best = max(votes, key=lambda k: votes[k])
    total = sum(votes.values())
    if total < 10 or votes[best] < 0.6 * total:
        return None
    return best
