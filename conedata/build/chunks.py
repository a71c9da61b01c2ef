"""A build's unit of work: a task (a run of annotations in name order, of a fixed size) and its
result (each crop's tallies, and the bytes it adds to each aggregate file), plain data that
goes to a worker process and back."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

from conedata.build.config import BuildConfig
from conedata.ledger import Annotated
from conedata.validate import Problem

CHUNK = 128  # crops per task: part of the release order, so never derived from --workers
MANIFEST_STAGE = ".manifest-files"  # manifest.json entries of the workers' files, staged
INPUTS = "inputs.csv"


@dataclass(frozen=True)
class Task:
    """The annotations a worker renders into the release folder `root`."""

    items: list[Annotated]
    config: BuildConfig
    root: str
    threads: int  # reader threads (S3), 0 to read in turn


class Done(NamedTuple):
    """What the main process needs of one crop; its text is in the chunk's streams."""

    status: str | None
    problems: list[Problem]
    digest: bytes | None  # the first 128 bits of the image's sha256: enough to tell images apart
    split: str
    group: str
    outputs: int
    shape: tuple[float, ...] | None  # the unrotated points / size and visibility: x, y, v, ...
    synthetic: bool  # rendered by `conedata demo`, not cut from a camera frame
    files: tuple[str, ...]  # the release files it wrote (removed again if it is a duplicate)
    framed: bool = False  # its source frame is known (else it is split on its own)
    review: str | None = None  # its label's review state (accepted, returned, none)


@dataclass
class ChunkResult:
    """A chunk's crops in order and, per aggregate file, the bytes each crop adds to it."""

    crops: list[Done]
    streams: dict[str, list[bytes]]  # release-relative file -> one bytes per crop (b"" for none)

    def records(self, drop: set[int]) -> Mapping[str, bytes]:
        """Per aggregate file, the bytes to append, without those of the crops at `drop`."""
        return {rel: b"".join(p for i, p in enumerate(parts) if i not in drop)
                for rel, parts in self.streams.items()}
