"""Worker processes' side of the pool: start-up, dying with the parent, per-item work.

A worker is spawned with two small arguments (the path of the pickled stage, the parent's
pid) so the spawn pipe never carries more than a few hundred bytes: a parent writing a big
payload into it blocks for good if the child dies first. The worker unpickles the stage
itself, ties its life to the parent's (``PR_SET_PDEATHSIG`` on Linux, plus a watchdog thread
everywhere) and reports set-up errors with its first batch.
"""

from __future__ import annotations

import ctypes
import os
import pickle
import signal
import sys
import threading
import time
import traceback
from pathlib import Path

from ..errors import ItemError, excerpt
from ..manifest import Item
from .stage import Stage

WORKER_CRASHED = "worker_crashed"
TIMED_OUT = "timed_out"  # an item that stalled its worker alone twice (``run.item_timeout``)
PARENT_POLL_SECONDS = 1.0

_STAGE: Stage | None = None
_SETUP_DONE = False
_INIT_ERROR: str | None = None


class WorkerSetupError(Exception):
    """A worker process could not load its stage or run `Stage.setup_worker` (raised to the
    main process with each batch)."""


def pin_threads() -> None:
    """One thread per worker: the pool gives the parallelism."""
    try:
        import cv2

        cv2.setNumThreads(1)
    except Exception:
        pass


def bind(stage: Stage) -> None:
    """Make `stage` the one `run_item` uses in this process."""
    global _STAGE
    pin_threads()
    _STAGE = stage


def _die_with_parent(parent_pid: int) -> None:
    """Exit when the parent does, however it dies (a SIGKILL gives it no chance to stop us)."""
    if sys.platform.startswith("linux"):
        try:
            pr_set_pdeathsig = 1
            ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # it died before the line above took effect
        os._exit(1)

    def watch() -> None:  # where prctl is missing, and for the parent's other threads' exits
        while True:
            time.sleep(PARENT_POLL_SECONDS)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="facesynth-parent-watch", daemon=True).start()


STACK_SIGNAL = getattr(signal, "SIGUSR2", None)  # `kill -USR2 <pid>`: every thread's stack on stderr


def dump_stacks_on_signal() -> None:
    """Print every thread's Python stack to stderr on `STACK_SIGNAL` (a job that seems stuck:
    what each process is waiting on), and go on."""
    import faulthandler

    if STACK_SIGNAL is None:
        return
    for stream in (sys.stderr, sys.__stderr__):  # stderr may be a capture without a file (tests, notebooks)
        try:
            stream.fileno()
        except (AttributeError, OSError, ValueError):
            continue
        faulthandler.register(STACK_SIGNAL, file=stream, all_threads=True)
        return


def child_init(stage_file: str, parent_pid: int) -> None:
    """Initializer of a worker process; cannot fail (errors come back with the first batch)."""
    global _INIT_ERROR
    _die_with_parent(parent_pid)
    # Ctrl-C reaches the whole process group: the main process alone handles it (and stops
    # the workers), so the terminal shows one message, not a traceback per worker
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    dump_stacks_on_signal()
    try:
        with open(stage_file, "rb") as f:
            bind(pickle.load(f))
    except Exception as e:
        _INIT_ERROR = f"loading the stage from {stage_file}: {type(e).__name__}: {excerpt(str(e), 200)}"


def child_setup() -> int:
    """Set the stage up once in this worker; returns the peak RSS so far (bytes)."""
    global _SETUP_DONE
    if _INIT_ERROR is not None:
        raise WorkerSetupError(_INIT_ERROR)
    if not _SETUP_DONE:
        assert _STAGE is not None
        try:
            _STAGE.setup_worker()
        except Exception as e:
            raise WorkerSetupError(f"{type(e).__name__}: {excerpt(str(e), 300)}") from None
        _SETUP_DONE = True
    return peak_rss()


def peak_rss() -> int:
    """Peak resident set size of this process so far, in bytes (0 where unknown).

    Linux: VmHWM of /proc/self/status -- getrusage's ru_maxrss survives exec, so a spawned
    worker would report its parent's size at the fork."""
    try:
        with open("/proc/self/status", "rb") as f:
            for line in f:
                if line.startswith(b"VmHWM:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        import resource

        kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return int(kb) * (1 if sys.platform == "darwin" else 1024)
    except (ImportError, OSError):
        return 0


def run_item(item: Item) -> tuple:
    """(key, "ok", Result) or (key, "failed", code, message): never raises for an item."""
    assert _STAGE is not None
    try:
        res = _STAGE.process(item)
        return (item.key, "ok", res)
    except ItemError as e:
        return (item.key, "failed", e.code, e.message)
    except MemoryError:
        return (item.key, "failed", "out_of_memory", f"{item.path}: out of memory")
    except RecursionError:
        return (item.key, "failed", "error", f"{item.path}: RecursionError")
    except Exception as e:  # a bug or an odd input must not kill the shard
        tb = traceback.extract_tb(e.__traceback__)
        where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
        # the text of an exception may quote the input it choked on: a short escaped excerpt only
        return (item.key, "failed", "error", f"{type(e).__name__}: {excerpt(str(e), 80)}{where}")


def run_batch(items: list[Item]) -> tuple[list[tuple], int]:
    """The results of `items` and this worker's peak RSS (bytes)."""
    child_setup()
    return [run_item(it) for it in items], peak_rss()
