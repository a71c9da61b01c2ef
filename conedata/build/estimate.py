"""The release's expected size, told before a long build: the bytes its first chunk added to the
release, scaled to every annotation the build reads."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from conedata.build.chunks import ChunkResult
from conedata.build.config import BuildConfig
from conedata.export.records import NPZ_STAGE
from conedata.split import SPLITS


@dataclass
class SizeEstimate:
    """Told once, after the first of several chunks."""

    annotations: int  # how many the build reads
    stage: Path  # the release being written
    cfg: BuildConfig
    told: bool = False

    def line(self, chunk: ChunkResult) -> str | None:
        """'expected release size: about …' after the first chunk of a build of more than one.

        A crop's bytes depend on its split above all (train's get every augmented view), so
        the sample's mean bytes per split are weighted by --split, not by the sample's own mix.
        """
        n = len(chunk.crops)
        if self.told or not n or self.annotations <= n:
            return None
        self.told = True
        total: dict[str, list[int]] = {}
        npz: dict[str, list[int]] = {}
        for i, done in enumerate(chunk.crops):
            if not done.outputs:
                continue  # rejected, unlabelled or dropped: nothing in the release
            size = sum((self.stage / rel).stat().st_size for rel in done.files)
            packed = sum(len(parts[i]) for rel, parts in chunk.streams.items()
                         if rel.startswith(NPZ_STAGE))
            total.setdefault(done.split, []).append(
                size + sum(len(parts[i]) for parts in chunk.streams.values()))
            npz.setdefault(done.split, []).append(packed)
        released = sum(len(v) for v in total.values())
        if not released:
            return None
        scale = self.annotations * released / n
        whole = scale * self._mean(total)
        line = (f"expected release size: about {_size(whole)} for {self.annotations} "
                f"annotations (from the first {n})")
        if "npz" in self.cfg.formats:
            line += f", npz {_size(scale * self._mean(npz))} of it" + (
                " before deflating" if self.cfg.compress else " (--compress deflates it)")
        return line

    def _mean(self, per_split: dict[str, list[int]]) -> float:
        """Bytes per released crop, each split's mean weighted by its --split share; a split
        the sample missed takes the mean of those with as many views a crop."""
        def views(split: str) -> int:
            return len(self.cfg.views(split))

        mean = 0.0
        for split, share in zip(SPLITS, self.cfg.split, strict=True):
            got = per_split.get(split) or [b for s, v in per_split.items()
                                            if views(s) == views(split) for b in v]
            got = got or [b for v in per_split.values() for b in v]
            mean += share / 100 * sum(got) / len(got)
        return mean


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    raise AssertionError("unreachable")
