"""The cached listing behind the claim queue: a cursor over `cone_img/`, read lazily page by
page (never the whole store per request), and the names known to have an annotation or a crop
record, merged from equally lazy listings of `annotations/` and `crops/`.

A stale cache costs an extra request, never a double claim: the claim protocol checks the store.
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Iterator

from conedata.layout import ANNOTATIONS as ANN_PREFIX
from conedata.layout import CROPS as META_PREFIX
from conedata.layout import IMAGES as IMG_PREFIX
from conedata.storage import Store

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp", ".bmp")
_END = "\U0010ffff"  # after every key: the listing is exhausted
# Look for crops added behind the cursor this often (a cheap listing after the last name).
REFRESH_SECONDS = 15.0
# Look for crop records made since the crops/ listing was exhausted this often.
META_REFRESH_SECONDS = 300.0
# Served processes split each page of names into blocks of this many and shuffle the blocks.
BLOCK = 32
# The lap drops the names known saved once this many (and a quarter of the names) are, so that a
# `next` near the end of a large store walks the crops left, not every crop it has passed.
COMPACT_AFTER = 256


class SortedKeys:
    """The `<prefix><name>.json` names of a store, merged lazily up to each name asked about.

    Both this listing and the crop cursor are sorted, so asking in cursor order reads each key
    once. `recheck` seconds after the listing is exhausted it is read again from its last key
    (None: never; something else covers keys added later).
    """

    def __init__(self, store: Store, prefix: str, recheck: float | None = None) -> None:
        self.store = store
        self.prefix = prefix
        self._recheck = recheck
        self._iter: Iterator[str] | None = None
        self._last = ""  # last key merged, or _END
        self._real_last = ""
        self._again_at = 0.0
        self.names: set[str] = set()

    def __contains__(self, name: str) -> bool:
        target = f"{self.prefix}{name}.json"
        if self._last == _END and self._recheck is not None and time.monotonic() > self._again_at:
            self._last = self._real_last
        while self._last < target:
            if self._iter is None:
                self._iter = self.store.list(self.prefix, start_after=self._last or None)
            key = next(self._iter, None)
            if key is None:
                self._iter = None
                self._last = _END
                if self._recheck is not None:
                    self._again_at = time.monotonic() + self._recheck
                break
            self._last = self._real_last = key
            if key.endswith(".json"):
                self.names.add(key[len(self.prefix):-5])
        return name in self.names


class CropCursor:
    """The crop names read so far and where the next lap over them stands.

    Not thread-safe: the claim queue calls it under its own lock. `has_meta` locks for itself.
    """

    def __init__(self, store: Store, *, shuffle: bool = False, order: str = "name") -> None:
        self.store = store
        # "uncertain": the whole listing at once, least confident predictions first.
        self.order = order
        # Served processes visit each page of names in their own random order, so two of them
        # rarely race for the same crop (a lost race costs two requests); tests keep the order.
        self._rng = random.Random() if shuffle else None
        self.names: list[str] = []  # cone_img/ names read so far (per page: blocks shuffled)
        self.pos = 0
        self._dropped = 0  # names dropped from `names` as saved (compact)
        self._done_at_compact = 0
        self.complete = False
        self._listing: Iterator[str] | None = None
        self._last_listed: str | None = None
        self._last_refresh = 0.0
        # The annotations listing is read once; the check after each claim covers later saves.
        self.done = SortedKeys(store, ANN_PREFIX)
        self._meta = SortedKeys(store, META_PREFIX, recheck=META_REFRESH_SECONDS)
        self._meta_lock = threading.Lock()

    @property
    def shuffled(self) -> bool:
        return self._rng is not None

    def more(self, n: int = 32 * BLOCK) -> bool:
        """Read up to `n` more crop names behind the cursor; False when the listing is done."""
        if self.complete:
            return False
        if self.order == "uncertain" and not self.names:
            return self._uncertain()
        if self._listing is None:
            last = IMG_PREFIX + self._last_listed if self._last_listed else None
            self._listing = self.store.list(IMG_PREFIX, start_after=last)
        page: list[str] = []
        for key in self._listing:
            name = key[len(IMG_PREFIX):]
            self._last_listed = name
            if "/" in name or not name.lower().endswith(IMAGE_SUFFIXES):
                continue
            page.append(name)
            if len(page) >= n:
                break
        else:
            self._listing = None
            self.complete = True
            self._last_refresh = time.monotonic()
        if self._rng is not None:
            # Visit the page's blocks in this process's own order, each block in name order:
            # two processes then mostly work in different blocks.
            blocks = [page[i:i + BLOCK] for i in range(0, len(page), BLOCK)]
            self._rng.shuffle(blocks)
            page = [name for block in blocks for name in block]
        self.names += page
        return bool(page)

    def _uncertain(self) -> bool:
        from conedata.predict import uncertain_order

        names = [key[len(IMG_PREFIX):] for key in self.store.list(IMG_PREFIX)]
        names = [n for n in names if "/" not in n and n.lower().endswith(IMAGE_SUFFIXES)]
        self.names = uncertain_order(self.store, names)
        self._last_listed = max(names, default=None)
        self.complete = True
        self._last_refresh = time.monotonic()
        return bool(self.names)

    def refresh(self) -> None:
        """After a complete pass, look for crops added after the last known name."""
        if self.complete and time.monotonic() - self._last_refresh > REFRESH_SECONDS:
            self.complete = False
            self.more()

    def compact(self) -> None:
        """Drop the names known saved from the lap, once enough are (amortised: each name is
        dropped once, so the cost per `next` does not grow with the store)."""
        newly = len(self.done.names) - self._done_at_compact
        if newly < max(COMPACT_AFTER, len(self.names) // 4):
            return
        done = self.done.names
        before = sum(1 for n in self.names[:self.pos] if n not in done)
        kept = [n for n in self.names if n not in done]
        self._dropped += len(self.names) - len(kept)
        self.names, self.pos = kept, before
        self._done_at_compact = len(done)

    def lap(self) -> Iterator[str]:
        """Names from the cursor on, one full lap, reading more pages as it goes."""
        seen = 0
        while True:
            if self.pos >= len(self.names) and not self.more():
                if not self.names:
                    return
                self.pos = 0
            if self.complete and seen >= len(self.names):
                return
            name = self.names[self.pos]
            self.pos += 1
            seen += 1
            yield name

    def skip_block(self, at: int) -> None:
        """Move past the block holding position `at` (another process is likely working there)."""
        if self.pos > at:
            self.pos = max(self.pos, (at // BLOCK + 1) * BLOCK)

    def known_done(self, name: str) -> bool:
        return name in self.done

    def mark_done(self, name: str) -> None:
        self.done.names.add(name)

    def left(self) -> int | None:
        """About how many crops are unlabelled, once the whole listing is read; else None."""
        return len(self.names) + self._dropped - len(self.done.names) if self.complete else None

    def has_meta(self, name: str) -> bool:
        """Whether `crops/<name>.json` exists (a record `conedata crop` left)."""
        with self._meta_lock:
            return name in self._meta
