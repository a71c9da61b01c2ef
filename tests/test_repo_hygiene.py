"""What the README's commands write into the repository root is ignored by git, so nothing they
make (above all `users.json.secret`, the session cookie key) is committed by accident."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def written_by_the_readme() -> set[str]:
    """Every relative path a README command writes (--out, --json, --csv, --plot, --users), and
    the files `conedata users add` and `serve` keep beside a users file."""
    text = (ROOT / "README.md").read_text()
    blocks = "\n".join(re.findall(r"```sh\n(.*?)```", text, re.S))
    paths = set(re.findall(r"--(?:out|json|csv|plot|users) ([^\s`]+)", blocks))
    paths = {p.rstrip("/") for p in paths if not p.startswith(("/", "s3://", "-"))}
    users = {p for p in paths if p.endswith(".json") and "users" in p} | {"users.json"}
    paths |= {f"{u}{suffix}" for u in users for suffix in (".secret", ".lock", ".logins")}
    # A name without an extension is a folder (a store, release, model, plots): git's folder
    # patterns match it only when it is asked as one.
    return {p if "." in Path(p).name else p + "/" for p in paths}


def test_the_readmes_outputs_are_ignored() -> None:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    paths = written_by_the_readme()
    assert {"users.json.secret", "release/", "model/", "report.html", "data/"} <= paths
    ignored = subprocess.run(["git", "check-ignore", "--no-index", "--stdin"], cwd=ROOT,
                             input="\n".join(sorted(paths)), capture_output=True, text=True)
    assert set(ignored.stdout.split()) == paths, sorted(paths - set(ignored.stdout.split()))
