"""The store: a local folder or an S3 prefix, with conditional writes as the one concurrency tool.

Every save and claim in conedata is a conditional write, so this package is the only place that
knows how concurrency is made safe: S3's `If-Match` / `If-None-Match: *` (`s3`), or locally an
exclusive lock file per key around a compare-then-`os.replace` (`local`). What both promise is in
`protocol`; this module names everything callers use and opens a store from its URL.
"""

from __future__ import annotations

import os
from urllib.parse import urlparse

from conedata import layout
from conedata.storage.local import LocalStore
from conedata.storage.protocol import (
    MAX_KEY_LENGTH,
    MAX_SEGMENT_BYTES,
    Entry,
    InvalidKey,
    NotAStore,
    NotFound,
    PreconditionFailed,
    Store,
    StoreError,
    StoreUnavailable,
    TooLarge,
    check_key,
    md5_etag,
    norm_etag,
    write_all,
)
from conedata.storage.s3 import S3_POOL_SIZE, WRITE_TOKEN, S3Store, s3_client

__all__ = [
    "MAX_KEY_LENGTH", "MAX_SEGMENT_BYTES", "S3_POOL_SIZE", "WRITE_TOKEN", "Entry", "InvalidKey",
    "LocalStore", "NotAStore", "NotFound", "PreconditionFailed", "S3Store", "Store", "StoreError",
    "StoreUnavailable", "TooLarge", "check_key", "md5_etag", "norm_etag", "open_store",
    "require_data", "s3_client", "write_all",
]


def require_data(store: Store) -> None:
    """Raise NotAStore unless `store` exists and holds something under cone_img/ or annotations/.

    A mistyped folder or prefix would otherwise read as an empty store: a validate with no
    problems, an empty release, a copy of nothing.
    """
    if isinstance(store, LocalStore) and not store.root.is_dir():
        raise NotAStore(f"store folder {store.root} "
                        + ("is not a folder" if store.root.exists() else "does not exist"))
    if not any(next(iter(store.list(prefix)), None) for prefix in layout.DATA_PREFIXES):
        raise NotAStore(f"{store.url} holds neither {' nor '.join(layout.DATA_PREFIXES)}: not a "
                        "conedata store (a mistyped path or prefix?)")


def open_store(url: str | os.PathLike[str], endpoint_url: str | None = None, *,
               existing: bool = False) -> Store:
    """S3Store for `s3://bucket/prefix`, LocalStore for a folder path or `file://` URL; with
    `existing`, one that must already hold a dataset (`require_data`)."""
    store = _open(os.fspath(url), endpoint_url)
    if existing:
        require_data(store)
    return store


def _open(url: str, endpoint_url: str | None) -> Store:
    parsed = urlparse(url)
    if parsed.scheme == "s3":
        if not parsed.netloc:
            raise StoreError(f"S3 URL has no bucket: {url!r}")
        return S3Store(s3_client(endpoint_url), parsed.netloc, parsed.path.lstrip("/"), url=url)
    if parsed.scheme == "file":
        return LocalStore(parsed.path)
    if parsed.scheme and len(parsed.scheme) > 1:
        raise StoreError(f"unsupported store URL {url!r}: use a folder path or s3://bucket/prefix")
    return LocalStore(url)
