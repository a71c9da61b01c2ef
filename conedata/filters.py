"""The rules that decide which annotations a release keeps: a labelled crop without errors,
and under `--drop warnings` without geometry warnings either (rejected and unlabelled crops are
left out by design; `conedata.validate` finds and names every problem)."""

from __future__ import annotations

from collections.abc import Iterable

from conedata.validate import Problem

DROPS = ("errors", "warnings")  # the values of --drop
KEPT_STATUS = "labeled"


def drops(severity: str, drop: str) -> bool:
    """Whether a problem of `severity` keeps its crop out of a release built with `--drop`."""
    return severity == "error" or (severity == "warning" and drop == "warnings")


def keeps(problems: Iterable[Problem], drop: str) -> bool:
    """Whether a labelled crop with these problems goes into a release built with `--drop`."""
    return not any(drops(p.severity, drop) for p in problems)
