"""Crop bytes, sizes and colour guesses, kept per process (crops are never rewritten, so every
cached value stays valid)."""

from __future__ import annotations

import io
import threading
from collections import OrderedDict
from typing import Any

from flask import abort
from PIL import Image, UnidentifiedImageError

from conedata.layout import image_key
from conedata.predict import read_prediction
from conedata.storage import md5_etag

from ..colors import guess_color


class ImageCache:
    """Crop bytes, sizes and colour guesses, kept per process (made by the app factory)."""

    def __init__(self, size: int = 512) -> None:
        self._lock = threading.Lock()
        self._bytes: OrderedDict[str, tuple[bytes, str]] = OrderedDict()
        self._sizes: dict[str, tuple[int, int]] = {}
        self._colors: dict[str, str | None] = {}
        self._max = size

    def get(self, store: Any, name: str) -> tuple[bytes, str]:
        key = image_key(name)
        with self._lock:
            hit = self._bytes.get(key)
            if hit is not None:
                self._bytes.move_to_end(key)
                return hit
        # The bytes only; the ETag is the MD5 S3 would give, the same in every process.
        data = store.read(key)
        etag = md5_etag(data)
        with self._lock:
            self._bytes[key] = (data, etag)
            if len(self._bytes) > self._max:
                self._bytes.popitem(last=False)
        return data, etag

    def size(self, store: Any, name: str) -> tuple[int, int]:
        with self._lock:
            got = self._sizes.get(name)
        if got is not None:
            return got
        data, _ = self.get(store, name)
        try:
            with Image.open(io.BytesIO(data)) as im:  # reads the header, not the pixels
                got = (int(im.width), int(im.height))
        except (UnidentifiedImageError, OSError):
            abort(422, f"{image_key(name)} is not an image the server can read")
        with self._lock:
            if len(self._sizes) > 500_000:
                self._sizes.clear()
            self._sizes[name] = got
        return got

    def color(self, store: Any, name: str) -> str | None:
        """`guess_color` of the crop's pixels (and its prediction's points, if it has one), worked
        out once per process."""
        with self._lock:
            if name in self._colors:
                return self._colors[name]
        got = guess_color(self.get(store, name)[0], self.size(store, name),
                          _predicted_points(store, name))
        with self._lock:
            if len(self._colors) > 500_000:
                self._colors.clear()
            self._colors[name] = got
        return got

    def warm(self, store: Any, name: str, *, color: bool) -> None:
        """Read what `POST /api/next` answers with (size, and the colour guess when `color`:
        a crop with a `crops/` record has its detector's colour), so it is ready in memory."""
        self.size(store, name)
        if color:
            self.color(store, name)


def _predicted_points(store: Any, name: str) -> list[tuple[float, float]] | None:
    """The six points of the crop's prediction in its own pixels, or None without a readable one."""
    pred = read_prediction(store, name)
    return list(pred.keypoints) if pred is not None and len(pred.keypoints) == 6 else None
