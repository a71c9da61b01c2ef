"""The colour guess that pre-fills a crop's colour from its pixels."""

from __future__ import annotations

import colorsys

import numpy as np
import pytest

from app.colors import _hsv, guess_color
from conedata import synth


def test_hsv_is_colorsys() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, size=(5000, 3)).astype(np.float64) / 255
    rgb[:50] = rgb[:50, :1]  # greys, where colorsys answers hue 0
    rgb[50:60] = 0.0
    hue, sat, val = _hsv(rgb)
    want = np.array([colorsys.rgb_to_hsv(*p) for p in rgb])
    np.testing.assert_allclose(np.c_[hue, sat, val], want, atol=1e-12)


@pytest.mark.parametrize("color", ["blue_cone", "yellow_cone", "orange_cone"])
def test_guess_names_the_synthetic_cone_colour_or_nothing(color: str) -> None:
    crops = [c for c in synth.generate(60, seed=3) if c.color == color]
    guesses = [guess_color(c.data) for c in crops]
    assert crops and all(g in (color, None) for g in guesses), guesses
    assert sum(g == color for g in guesses) >= len(crops) // 2


@pytest.mark.parametrize("data", [b"", b"not an image", b"\xff\xd8\xff\xe0" + b"\0" * 20])
def test_guess_of_broken_bytes_is_none(data: bytes) -> None:
    assert guess_color(data) is None
