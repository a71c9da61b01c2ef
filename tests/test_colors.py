"""The colour guess that pre-fills a crop's colour from its pixels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.colors import guess_color
from conedata import synth


@pytest.mark.parametrize(("bgr", "want"), [
    ((200, 60, 20), "blue_cone"), ((20, 210, 230), "yellow_cone"),
    # Orange without a white stripe says neither small nor large: left unset.
    ((10, 100, 240), None),
    ((128, 128, 128), None), ((200, 60, 200), None)])  # grey and magenta: no cone colour
@pytest.mark.parametrize("size", [(40, 60), (300, 280)])
@pytest.mark.parametrize("ext", [".jpg", ".png"])
def test_guess_of_a_plain_colour(bgr: tuple[int, int, int], want: str | None, size: tuple[int, int],
                                 ext: str) -> None:
    img = np.full((size[1], size[0], 3), bgr, np.uint8)
    data = cv2.imencode(ext, img)[1].tobytes()
    assert guess_color(data) == want
    assert guess_color(data, size) == want  # the reduced-scale decode of a big JPEG


@pytest.mark.parametrize("color", ["blue_cone", "yellow_cone", "orange_cone", "large_orange_cone"])
def test_guess_names_the_synthetic_cone_colour_or_nothing(color: str) -> None:
    crops = [c for c in synth.generate(60, seed=3) if c.color == color]
    guesses = [guess_color(c.data) for c in crops]
    assert crops and all(g in (color, None) for g in guesses), guesses
    assert sum(g == color for g in guesses) >= len(crops) // 2


@pytest.mark.parametrize("data", [b"", b"not an image", b"\xff\xd8\xff\xe0" + b"\0" * 20])
def test_guess_of_broken_bytes_is_none(data: bytes) -> None:
    assert guess_color(data) is None
