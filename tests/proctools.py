"""Process helpers for the tests that kill things: children of a process, waiting for them."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path


def children(pid: int) -> set[int]:
    """Pids of the direct children of `pid` (Linux /proc)."""
    out: set[int] = set()
    task_dir = Path(f"/proc/{pid}/task")
    try:
        for t in task_dir.iterdir():
            try:
                out.update(int(c) for c in (t / "children").read_text().split())
            except OSError:
                continue
    except OSError:
        pass
    return out


def alive(pid: int) -> bool:
    """Whether `pid` runs (a zombie does not count)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def wait_until(cond, timeout: float, interval: float = 0.01) -> bool:
    """Poll `cond()` until it is true (True) or `timeout` seconds pass (False)."""
    end = time.time() + timeout
    while time.time() < end:
        if cond():
            return True
        time.sleep(interval)
    return bool(cond())


def kill(pid: int, sig: int = signal.SIGKILL) -> bool:
    try:
        os.kill(pid, sig)
        return True
    except ProcessLookupError:
        return False


def wait_gone(pids, timeout: float) -> set[int]:
    """Wait up to `timeout` s for every pid in `pids` to end; returns those still alive."""
    pids = set(pids)
    wait_until(lambda: not any(alive(p) for p in pids), timeout, 0.05)
    return {p for p in pids if alive(p)}


def python_children(pid: int) -> set[int]:
    """Children of `pid` that are worker processes of the runner (spawned Pythons; not the
    resource tracker multiprocessing also starts)."""
    out = set()
    for c in children(pid):
        try:
            cmd = Path(f"/proc/{c}/cmdline").read_bytes()
        except OSError:
            continue
        if b"spawn_main" in cmd:
            out.add(c)
    return out
