"""A claim as stored in `claims/<name>.json`: who labels a crop, until when."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime

from conedata.layout import IMAGES as IMG_PREFIX


def iso(ts: float) -> str:
    return datetime.fromtimestamp(ts, UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


@dataclass(frozen=True)
class Claim:
    """One labeler's exclusive hold on one crop until `expires` (a Unix time)."""

    name: str
    labeler: str
    claimed_at: float
    expires: float
    etag: str | None = None
    # In this process's memory only: `next` has handed it to the labeler already, who may have
    # saved it since through another server process.
    handed: bool = field(default=False, compare=False)

    @property
    def image(self) -> str:
        return IMG_PREFIX + self.name

    def live(self, now: float | None = None) -> bool:
        return self.expires > (time.time() if now is None else now)

    def to_json(self) -> bytes:
        return json.dumps({
            "image": self.image, "labeler": self.labeler,
            "claimed_at": iso(self.claimed_at), "expires_at": iso(self.expires),
            "claimed_ts": self.claimed_at, "expires_ts": self.expires,
        }).encode()

    @classmethod
    def parse(cls, name: str, data: bytes, etag: str | None) -> Claim:
        try:
            d = json.loads(data)
            return cls(name, str(d["labeler"]), float(d["claimed_ts"]), float(d["expires_ts"]), etag)
        except (ValueError, KeyError, TypeError):
            # An unreadable claim protects nothing: treat it as long expired.
            return cls(name, "", 0.0, 0.0, etag)
