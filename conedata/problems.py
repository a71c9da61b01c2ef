"""Named problems of a store and the report that counts them.

Reasons have a severity: `error` (the crop cannot go into a release), `warning` (implausible
geometry: kept unless the build says `--drop warnings`; a crop without a source frame, a stray
file: kept) and `info` (rejected, unlabelled or returned crops, left out by design). The report is machine-readable JSON in the manner of Datumaro's `validate`,
written by `conedata validate` and into every release as validation.json.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from typing import IO, Any

from conedata.images import MAX_BYTES, MAX_SIDE, MIN_SIDE

EXAMPLES = 5

REASONS: dict[str, tuple[str, str]] = {
    "invalid_json": ("error", "annotation file is not valid JSON"),
    "keypoint_count": ("error", "annotation does not hold exactly six keypoints"),
    "keypoint_not_finite": ("error", "a keypoint coordinate is NaN or infinite"),
    "keypoint_outside_image": ("error", "a keypoint lies outside the image"),
    "bad_visibility": ("error", "visibility missing or not 0/1/2 for each point"),
    "schema_error": ("error", "annotation does not follow the schema"),
    "missing_image": ("error", "annotation without an image"),
    "unreadable": ("error", "the store could not return the object"),
    "undecodable_image": ("error", "image bytes do not decode (truncated, not an image)"),
    "image_too_large": ("error", f"image over {MAX_SIDE} px a side or {MAX_BYTES >> 20} MB"),
    "size_mismatch": ("error", "image size differs from the annotation's width/height"),
    "too_small": ("error", f"crop under {MIN_SIDE} px a side"),
    "duplicate_image": ("error", "the same image bytes under another name (kept: the first)"),
    "name_collision": ("error", "two crops with the same name stem (kept: the first)"),
    "stray_file": ("warning", "a file under annotations/ that is not <image>.json"),
    "no_source": ("warning", "labelled crop without a source frame in a store where others have "
                             "one: split on its own, apart from its frame's crops"),
    "unlabelled": ("info", "image without annotation"),
    "returned": ("info", "returned by a reviewer (or clean): not released until fixed "
                         "(build --include-returned releases it)"),
    "not_reviewed": ("info", "not accepted by a reviewer (left out by build --reviewed-only)"),
}


def reason_info(reason: str) -> tuple[str, str]:
    """(severity, description) of a reason, including `rejected:<why>` and `geometry:<code>`."""
    if reason.startswith("rejected:"):
        return "info", f"rejected by a labeler as {reason.split(':', 1)[1]}"
    if reason.startswith("geometry:"):
        return "warning", f"implausible cone geometry ({reason.split(':', 1)[1]})"
    return REASONS[reason]


@dataclass(frozen=True, slots=True)
class Problem:
    """One finding: which reason, which object, what exactly."""

    reason: str
    key: str
    message: str

    @property
    def severity(self) -> str:
        return reason_info(self.reason)[0]

    def to_dict(self) -> dict[str, str]:
        return {"reason": self.reason, "severity": self.severity, "key": self.key,
                "message": self.message}


def report(store_url: str, problems: list[Problem], counts: dict[str, int]) -> dict[str, Any]:
    """The JSON report: counts, one entry per reason (count + examples), every problem."""
    problems = sorted(problems, key=lambda p: (p.key, p.reason))
    rep = summary(store_url, problems, counts)
    rep["problems"] = [p.to_dict() for p in problems]
    return rep


def summary(store_url: str, problems: Iterable[Problem], counts: dict[str, int]) -> dict[str, Any]:
    """The report without its list of every problem, from problems sorted by key and reason
    (one pass, memory bounded by the number of reasons)."""
    by_reason: dict[str, dict[str, Any]] = {}
    severities: Counter[str] = Counter()
    for p in problems:
        got = by_reason.setdefault(p.reason, {"count": 0, "examples": []})
        got["count"] += 1
        if len(got["examples"]) < EXAMPLES:
            got["examples"].append({"key": p.key, "message": p.message})
        severities[p.severity] += 1
    order = {"error": 0, "warning": 1, "info": 2}
    reasons = {}
    for reason in sorted(by_reason, key=lambda r: (order[reason_info(r)[0]], r)):
        severity, description = reason_info(reason)
        reasons[reason] = {"severity": severity, "description": description, **by_reason[reason]}
    return {
        "store": store_url,
        "counts": counts,
        "errors": severities["error"],
        "warnings": severities["warning"],
        "reasons": reasons,
    }


def write_report(fp: IO[str], rep: dict[str, Any], problems: Iterable[Problem]) -> None:
    """`json.dump({**rep, "problems": [...]}, fp, indent=1)`, the problems streamed one by one
    (sorted as for `summary`): a store of a million unlabelled crops is a million problems.
    Each problem's text values are encoded by json's C encoder; `indent` would use its much
    slower Python one."""
    head = json.dumps({**rep, "problems": []}, indent=1)
    fp.write(head.removesuffix("]\n}"))
    sep = "\n"
    for p in problems:
        fields = ",\n".join([f"   {json.dumps(k)}: {json.dumps(v)}" for k, v in p.to_dict().items()])
        fp.write(f"{sep}  {{\n{fields}\n  }}")
        sep = ",\n"
    fp.write("]\n}" if sep == "\n" else "\n ]\n}")


def format_table(rep: dict[str, Any], width: int | None = None) -> str:
    """The report as a plain-text table for the terminal."""
    import shutil

    width = width or max(100, shutil.get_terminal_size((120, 24)).columns)
    lines = [f"store {rep['store']}"]
    lines.append("  " + "  ".join(f"{k} {v}" for k, v in rep["counts"].items()))
    if not rep["reasons"]:
        lines.append("no problems found")
        return "\n".join(lines)
    lines.append(f"{'severity':<8} {'reason':<28} {'count':>6}  example")
    for reason, info in rep["reasons"].items():
        ex = info["examples"][0]
        text = f"{ex['key']}: {ex['message']}"
        room = max(20, width - 46)
        if len(text) > room:
            text = text[: room - 1] + "…"
        lines.append(f"{info['severity']:<8} {reason:<28} {info['count']:>6}  {text}")
    lines.append(f"{rep['errors']} errors, {rep['warnings']} warnings")
    return "\n".join(lines)
