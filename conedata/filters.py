"""The rules that decide which annotations a release keeps: a labelled crop without errors,
and under `--drop warnings` without geometry warnings either (rejected and unlabelled crops are
left out by design; `conedata.validate` finds and names every problem); and by its review: a
label a reviewer (or `clean --requeue`) returned is not released until it is fixed, unless
`--include-returned`; `--reviewed-only` releases accepted labels only."""

from __future__ import annotations

from collections.abc import Iterable

from conedata.validate import Problem


def drops(severity: str, drop: str) -> bool:
    """Whether a problem of `severity` keeps its crop out of a release built with `--drop`."""
    return severity == "error" or (severity == "warning" and drop == "warnings")


def review_hold(key: str, review: str | None, *, include_returned: bool = False,
                reviewed_only: bool = False) -> Problem | None:
    """The problem that keeps a labelled crop with this review state out of the release, if
    one does (`key` is its annotation's)."""
    if review == "returned" and not include_returned:
        return Problem("returned", key, "returned for a fix that has not been saved yet")
    if reviewed_only and review != "accepted":
        return Problem("not_reviewed", key, "no reviewer accepted this label")
    return None


def releasable(problems: Iterable[Problem], drop: str) -> bool:
    """Whether a labelled crop with these problems goes into a release built with `--drop`."""
    return not any(drops(p.severity, drop) for p in problems)
