"""What a build did: counts per split, what was left out and why, for the table and the files."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from conedata import filters
from conedata.build.config import PLACEHOLDER_KAGGLE_ID, BuildConfig
from conedata.split import SPLITS


@dataclass
class Summary:
    """What a build did, for the table at the end and for the manifest."""

    out: str
    crops: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SPLITS, 0))
    groups: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SPLITS, 0))
    outputs: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SPLITS, 0))
    dropped: dict[str, int] = field(default_factory=dict)
    excluded: dict[str, int] = field(default_factory=dict)  # rejected / unlabelled, by design
    warnings: dict[str, int] = field(default_factory=dict)
    statuses: dict[str, int] = field(default_factory=dict)
    errors: int = 0
    synthetic: int = 0  # crops of the release rendered by `conedata demo`
    unframed: int = 0  # crops of the release without a source frame: each split on its own
    reviews: dict[str, int] = field(default_factory=dict)  # review state -> crops released
    placeholder_id: bool = False  # dataset-metadata.json's id is the default: set it to upload
    zip: str | None = None
    stale_zip: str | None = None  # the replaced release's archive, deleted
    leftover: str | None = None  # the replaced release, if it could not be deleted

    def realised(self) -> dict[str, float]:
        total = sum(self.crops.values()) or 1
        return {s: round(self.crops[s] / total, 4) for s in SPLITS}

    def table(self) -> str:
        r = self.realised()
        lines = [f"{'split':<6} {'crops':>7} {'groups':>7} {'outputs':>8} {'share':>7}"]
        for s in SPLITS:
            lines.append(f"{s:<6} {self.crops[s]:>7} {self.groups[s]:>7} {self.outputs[s]:>8} "
                         f"{r[s]:>7.1%}")
        lines.append(f"{'total':<6} {sum(self.crops.values()):>7} {sum(self.groups.values()):>7} "
                     f"{sum(self.outputs.values()):>8}")
        for title, counts in (("dropped (errors)", self.dropped), ("warnings", self.warnings),
                              ("left out by design", self.excluded),
                              ("review states released", self.reviews)):
            if counts:
                lines.append(f"{title}: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
        lines.append(f"release: {self.out}" + (f"  zip: {self.zip}" if self.zip else ""))
        if self.stale_zip:
            lines.append(f"deleted {self.stale_zip}: the archive of the release this one replaced")
        if self.placeholder_id:
            lines.append(f"Kaggle: dataset-metadata.json has the placeholder id {PLACEHOLDER_KAGGLE_ID}; "
                         f"rebuild with --kaggle-id OWNER/SLUG before `kaggle datasets create -p "
                         f"{self.out} --dir-mode zip`")
        if self.leftover:
            lines.append(f"the release it replaced could not be deleted: {self.leftover}")
        return "\n".join(lines)


def tally(summary: Summary, reasons: dict[str, dict[str, Any]], cfg: BuildConfig) -> None:
    """The summary's counts from the report's reasons."""
    for reason, info in reasons.items():
        n, sev = info["count"], info["severity"]
        if sev == "error":
            summary.dropped[reason] = summary.dropped.get(reason, 0) + n
            summary.errors += n
        elif sev == "warning":
            dropped = reason.startswith("geometry:") and filters.drops(sev, cfg.drop)
            counts = summary.dropped if dropped else summary.warnings
            counts[reason] = counts.get(reason, 0) + n
        else:
            key = reason.split(":")[0]
            summary.excluded[key] = summary.excluded.get(key, 0) + n


