"""A folder store sweeps the temp files of writers that died (kill -9) out of `.tmp/`, and
never the temp file of a live write."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from conedata.storage import LocalStore
from conedata.storage.local import TMP_MAX_AGE

# A writer that stalls in fsync (a slow disk) after its temp file is whole.
STALLED = textwrap.dedent("""
    import os, sys, time
    from conedata.storage import LocalStore
    os.fsync = lambda fd: time.sleep(3600)
    LocalStore(sys.argv[1]).put("annotations/big.json", b"x" * 200_000)
""")


def stalled_writer(root: Path) -> subprocess.Popen[bytes]:
    """A process in the middle of a write, its temp file under .tmp/ whole."""
    before = set((root / ".tmp").glob("*")) if (root / ".tmp").exists() else set()
    proc = subprocess.Popen([sys.executable, "-c", STALLED, str(root)])
    deadline = time.monotonic() + 30
    while not [p for p in (root / ".tmp").glob("*") if p not in before
               and p.stat().st_size == 200_000]:
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.02)
    return proc


def test_temp_files_of_killed_writers_are_swept_and_live_ones_kept(tmp_path: Path) -> None:
    root = tmp_path / "store"
    LocalStore(root).put("cone_img/a.png", b"png")
    killed = stalled_writer(root)
    os.kill(killed.pid, signal.SIGKILL)
    killed.wait()
    left = list((root / ".tmp").iterdir())
    assert len(left) == 1 and left[0].stat().st_size == 200_000
    live = stalled_writer(root)  # still writing, and as old as a write can look
    try:
        # Young, the dead writer's file may yet be a live write's: a new process keeps it.
        LocalStore(root).put("annotations/b.json", b"{}")
        assert len(list((root / ".tmp").iterdir())) == 2
        old = time.time() - TMP_MAX_AGE - 60
        os.utime(left[0], (old, old))
        # A new process's first write sweeps it; the live write's temp file stays.
        LocalStore(root).put("annotations/c.json", b"{}")
        assert not left[0].exists() and len(list((root / ".tmp").iterdir())) == 1
        assert LocalStore(root).sweep_tmp() == 0
    finally:
        live.kill()
        live.wait()
    assert LocalStore(root).get("annotations/c.json")[0] == b"{}"
