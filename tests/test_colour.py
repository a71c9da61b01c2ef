"""conedata.colour: the stripe and body masks the keypoints outline, and the colour call."""

from __future__ import annotations

from collections import Counter

import cv2
import numpy as np
import pytest

from conedata import colour, synth
from conedata.schema import CONE_COLORS

COLOURS = ("blue_cone", "yellow_cone", "orange_cone", "large_orange_cone")


@pytest.mark.parametrize("color", COLOURS)
def test_masks_hold_the_stripe_and_the_body_paint(color: str) -> None:
    r = synth.render_cone(np.random.default_rng(4), color=color, height=160, clean=True)
    body, stripe = colour.masks(r.image.shape[:2], np.array(r.keypoints))
    assert body.sum() > 200 and stripe.sum() > 200 and not (body & stripe).any()
    rgb = r.image[..., ::-1].astype(float)
    for mask, layer in ((body, "body"), (stripe, "stripe")):
        got = np.median(rgb[mask], axis=0)
        assert np.abs(got - r.palette[layer]).max() < 12, (layer, got, r.palette[layer])


def test_a_mask_without_room_falls_back_to_the_whole_polygon() -> None:
    kp = np.array([[10, 14], [10.5, 12], [10.5, 11], [12.5, 11], [12.5, 12], [13, 14]])
    body, stripe = colour.masks((20, 20), kp)
    assert body.sum() >= colour.MIN_PIXELS and stripe.sum() >= 2


def test_rendered_cones_of_each_colour_are_named_and_never_swapped() -> None:
    calls: Counter[tuple[str, str]] = Counter()
    for c in synth.generate(240, seed=11):
        img = cv2.imdecode(np.frombuffer(c.data, np.uint8), cv2.IMREAD_COLOR)
        est = colour.classify(img, np.array(c.keypoints))
        assert est.color in CONE_COLORS and abs(sum(est.probabilities.values()) - 1) < 1e-3
        calls[(c.color, est.color)] += 1
    assert calls[("blue_cone", "yellow_cone")] == calls[("yellow_cone", "blue_cone")] == 0
    for color in COLOURS:
        mine = {k: v for k, v in calls.items() if k[0] == color}
        total = sum(mine.values())
        confident = {k: v for k, v in mine.items() if k[1] != "unknown_cone"}
        assert total and sum(confident.values()) >= 0.9 * total, mine
        assert mine.get((color, color), 0) == sum(confident.values()), mine  # confident = right


def test_disagreeing_evidence_is_unknown() -> None:
    # A blue body under a black stripe is no cone of the rules: doubt, not a guess.
    r = synth.render_cone(np.random.default_rng(1), color="blue_cone", height=120, clean=True)
    _, stripe = colour.masks(r.image.shape[:2], np.array(r.keypoints), )
    img = r.image.copy()
    full = colour._mask(img.shape[:2], np.array(r.keypoints)[[1, 2, 3, 4]], shrink=-0.1)
    img[full | stripe] = (30, 30, 30)
    assert colour.classify(img, np.array(r.keypoints)).color == "unknown_cone"
    assert colour.classify(img[:2, :2], np.array(r.keypoints)).color == "unknown_cone"
    assert colour.classify(r.image, np.full((6, 2), np.nan)).color == "unknown_cone"


def test_the_app_prefill_uses_the_keypoints_and_keeps_its_fallback() -> None:
    from app.colors import guess_color

    crops = list(synth.generate(120, seed=3))
    plain = [guess_color(c.data) for c in crops]
    keyed = [guess_color(c.data, keypoints=c.keypoints) for c in crops]
    assert all(k in (c.color, None) for c, k in zip(crops, keyed, strict=True))
    assert sum(k == c.color for c, k in zip(crops, keyed, strict=True)) > \
        sum(p == c.color for c, p in zip(crops, plain, strict=True))
    # Points that outline nothing: the middle-third guess as before.
    nowhere = [(0.0, 0.0)] * 6
    assert [guess_color(c.data, keypoints=nowhere) for c in crops[:20]] == plain[:20]
