"""The process pool: items in, results out (unordered), with workers that may die.

One worker: everything in this process. N > 1: N - 1 spawned worker processes, set up once per
job, plus this process, which between writing results works on an item itself whenever every
worker has work queued and no result is waiting -- N busy processes on N cores rather than
N + 1 competing for them (unless the stage sets ``main_process_works = False``).

A worker process that dies (a crash in native code, the OOM killer, a stray ``kill``) does not
hang or stop the job: the pool is restarted, the items that were in flight are retried one at a
time, and one that kills a worker on its own twice is failed as ``worker_crashed`` (twice, so
that a single kill from outside never costs an item). Workers that send no result for
``run.item_timeout`` seconds are stopped the same way (an item that stalls one alone twice fails
as ``timed_out``); an item this process itself works on that long cannot be stopped from inside,
so a watchdog thread hands it to `on_main_timeout` (the job journals it and ends the run).

The executor notices a dead worker itself, except when the worker died part-way through writing
its result into the pool's one result pipe: the executor's thread then waits for the rest of that
message for ever. So the pool watches its workers too: one dead for `UNNOTICED_DEATH_SECONDS` with
the executor none the wiser, and the pool kills its workers and closes its own end of that pipe;
the executor reads the end of the pipe, and breaks as after any death.
"""

from __future__ import annotations

import collections
import functools
import multiprocessing as mp
import multiprocessing.connection
import os
import queue
import threading
import time
import weakref
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Iterator

from ..errors import JobError, excerpt
from ..manifest import Item
from . import worker as W
from .stage import Stage

MAX_RESTARTS_WITHOUT_RESULT = 4
MAX_START_FAILURES = 2  # pools in a row whose every worker died before it could start
SOLO_DEATHS_TO_BLAME = 2  # an item alone in a worker when it died, this many times: its fault
QUEUED_PER_WORKER = 2  # one running, one waiting: a worker never idles for want of work
SHUTDOWN_GRACE_SECONDS = 30.0  # idle workers exit at once; one still busy after this is killed
UNNOTICED_DEATH_SECONDS = 3.0  # a worker dead this long and no future broken: the executor is stuck
WATCH_SECONDS = 0.5  # how often a pool waiting for results looks at its workers
STALL_WARN_SECONDS = 600.0  # waiting this long for any result: say which items are in flight (once a wait)


def default_workers() -> int:
    """CPU cores this process may use: its SLURM allocation (SLURM_CPUS_PER_TASK, else
    SLURM_JOB_CPUS_PER_NODE such as ``4`` or ``4(x2)``) inside a SLURM job -- where the task
    plugin may not restrict the affinity mask -- else the affinity mask."""
    env = os.environ.get("SLURM_CPUS_PER_TASK") or (
        os.environ.get("SLURM_JOB_CPUS_PER_NODE", "").split("(")[0].split(",")[0] if os.environ.get("SLURM_JOB_ID") else "")
    if env and env.isdigit():
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


class Pool:
    """See the module docstring. `stage_file`: the stage pickled before any set-up (what each
    spawned worker loads); needed when workers > 1."""

    def __init__(self, stage: Stage, workers: int, stage_file: Path | None = None, item_timeout: float = 0.0):
        self.stage = stage
        self.item_timeout = float(item_timeout)  # run.item_timeout: 0 waits for ever
        self.stall_killed = False  # the pool stopped its workers for a stall (their deaths are that)
        self.main_item: tuple | None = None  # (item, monotonic start) while this process works on one
        self.on_main_timeout = None  # callable(item, seconds): this process stuck on an item (it must not return)
        self._watchdog = None
        self._closed = threading.Event()  # ends the watchdog (close)
        self.workers = workers
        self.stage_file = stage_file
        self.executor = None
        self.restarts = 0
        self.start_failures = 0
        self.started = False  # a worker of the current pool came up
        self.ready = 0  # workers of the current pool that are set up
        self.broke = False
        self.generation = 0
        self.solo_deaths: collections.Counter = collections.Counter()
        self.peak_rss_workers = 0
        self.on_stall = None  # callable(message, **fields): told of a long wait for results (the job's log)
        self.main_works = workers <= 1 or stage.main_process_works
        if workers > 1:
            if stage_file is None:
                raise ValueError("Pool: workers > 1 needs the pickled stage's file")
            for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ.setdefault(var, "1")
            self._start()  # the workers set up while this process does
        if self.main_works:
            W.bind(stage)
            try:
                stage.setup_worker()
            except BaseException:
                self.close(terminate=True)
                raise

    def _start(self) -> None:
        n = self.workers - 1 if self.main_works else self.workers
        self.executor = ProcessPoolExecutor(n, mp_context=mp.get_context("spawn"), initializer=W.child_init,
                                            initargs=(str(self.stage_file), os.getpid()))
        self.children = n
        self.started = False
        self.ready = 0
        self.broke = False  # a worker of this pool died (seen by its warm-up task)
        self.dead_since = None  # when a dead worker of this pool was first seen by the pool itself
        self.generation += 1
        for _ in range(n):  # processes start on demand: start (and set up) them all now
            self.executor.submit(W.child_setup).add_done_callback(functools.partial(self._warmed_up, self.generation))

    def _warmed_up(self, generation: int, fut) -> None:
        # a worker ran its first task: it imported, unpickled the stage and started (its set-up
        # errors, if any, come back with its first batch). Runs in the executor's thread.
        if generation != self.generation or fut.cancelled():
            return  # of a pool restarted since
        if fut.exception() is None:
            self.started = True
            self.ready += 1
            self.peak_rss_workers = max(self.peak_rss_workers, fut.result())
        elif isinstance(fut.exception(), BrokenProcessPool):
            self.broke = True
        else:
            self.started = True

    def _run_here(self, item: Item) -> tuple:
        """`item` worked on in this process, under the watchdog's eye (`run.item_timeout`)."""
        if self.item_timeout and self.on_main_timeout is not None and self._watchdog is None:
            self._watchdog = threading.Thread(target=_watch_main, args=(weakref.ref(self), self._closed),
                                              name="facesynth-item-watchdog", daemon=True)
            self._watchdog.start()
        self.main_item = (item, time.monotonic())
        try:
            return W.run_item(item)
        finally:
            self.main_item = None

    def map(self, items: list[Item]) -> Iterator[tuple]:
        if self.executor is None:
            for it in items:
                yield self._run_here(it)
            return
        todo = collections.deque(items)
        suspects: collections.deque = collections.deque()  # in flight when a worker died
        inflight: dict = {}  # future -> its items
        finished: "queue.SimpleQueue" = queue.SimpleQueue()
        while todo or suspects or inflight:
            if self.broke and not inflight:  # a worker died with no work of ours: start anew
                self._restart(inflight, [])
            if suspects:  # one at a time, so a crash names its item
                if not inflight and not self._submit([suspects.popleft()], inflight, finished, suspects):
                    self._restart(inflight, [])
            else:
                # while workers start (seconds: imports, models), this process does the work itself
                # rather than queue it behind them; it does not when it must not work
                capacity = QUEUED_PER_WORKER * (self.ready if self.main_works else self.children)
                while todo and len(inflight) < capacity:
                    # smaller batches near the end keep the processes finishing together
                    n = max(1, min(8, len(todo) // (2 * self.workers)))
                    if not self._submit([todo.popleft() for _ in range(n)], inflight, finished, todo):
                        if not inflight:  # else their futures report the break below
                            self._restart(inflight, [])
                        break
            done = []
            while not finished.empty():
                done.append(finished.get())
            if not done:
                if todo and self.main_works and not suspects:
                    yield self._run_here(todo.popleft())
                    continue
                if not inflight:  # the pool was just restarted: submit again
                    continue
                done.append(self._next_finished(finished, inflight))
            broken = []
            for fut in done:
                batch = inflight.pop(fut, None)
                if batch is None:  # of a pool restarted since; its items are suspects already
                    continue
                try:
                    results, rss = fut.result()
                except BrokenProcessPool:
                    broken.append(batch)
                    continue
                except W.WorkerSetupError as e:
                    raise JobError(f"a worker process could not set up ({e}); nothing of this shard's "
                                   "remaining work was done: fix it and rerun to resume") from None
                except Exception as e:  # e.g. a result that cannot be pickled
                    for it in batch:
                        yield (it.key, "failed", "error", f"{type(e).__name__} returning the result: "
                               f"{excerpt(str(e), 80)}")
                    continue
                self.restarts = 0
                self.peak_rss_workers = max(self.peak_rss_workers, rss)
                yield from results
            if broken:
                alone = len(broken) == 1 and len(broken[0]) == 1 and not inflight
                stalled, self.stall_killed = self.stall_killed, False
                self._restart(inflight, broken)
                if alone:
                    it = broken[0][0]
                    self.solo_deaths[it.key] += 1
                    if self.solo_deaths[it.key] >= SOLO_DEATHS_TO_BLAME:
                        self.restarts = 0  # the restarts named their item: progress
                        if stalled:
                            yield (it.key, "failed", W.TIMED_OUT,
                                   f"{it.path}: no result for {self.item_timeout:g} s (run.item_timeout) with the "
                                   f"item alone in its worker, {SOLO_DEATHS_TO_BLAME} times; the worker was stopped "
                                   "and the other items went on")
                        else:
                            yield (it.key, "failed", W.WORKER_CRASHED,
                                   f"{it.path}: the worker process died while working on it, "
                                   f"{SOLO_DEATHS_TO_BLAME} times (a crash in native code or the out-of-memory "
                                   "killer); the other items went on")
                        continue
                suspects.extend(it for batch in broken for it in batch)

    def _next_finished(self, finished: "queue.SimpleQueue", inflight: dict):
        """The next finished future; meanwhile, a pool whose executor missed a death is unstuck,
        and a wait of `STALL_WARN_SECONDS` is reported (`on_stall`) with the items in flight."""
        since, warned = time.monotonic(), False
        while True:
            try:
                return finished.get(timeout=WATCH_SECONDS)
            except queue.Empty:
                pass
            procs = self._processes()
            waited = time.monotonic() - since
            if procs and self.item_timeout and waited >= self.item_timeout:
                message, fields = stall_message(waited, inflight, procs)
                if self.on_stall is not None:
                    self.on_stall(f"{message}: stopping the workers (run.item_timeout {self.item_timeout:g} s); "
                                  "their items are retried one at a time", **fields)
                self.stall_killed = True
                _unstick(procs, _result_writer(self.executor))  # the executor breaks: the futures follow
                since = time.monotonic()
                continue
            if not warned and self.on_stall is not None and waited >= STALL_WARN_SECONDS:
                warned = True
                message, fields = stall_message(waited, inflight, procs)
                pids = " ".join(map(str, fields["worker_pids"])) or "<pid>"
                self.on_stall(f"{message}. Still waiting: `kill -USR2 {pids}` prints where each worker is", **fields)
            try:
                dead = bool(procs) and bool(mp.connection.wait([p.sentinel for p in procs], timeout=0))
            except (OSError, ValueError):  # the executor closed a sentinel as it broke: its futures follow
                dead = False
            if not dead:
                self.dead_since = None
                continue
            now = time.monotonic()
            self.dead_since = self.dead_since or now
            if now - self.dead_since >= UNNOTICED_DEATH_SECONDS:
                self.dead_since = None
                _unstick(procs, _result_writer(self.executor))

    def _processes(self) -> list:
        return _worker_processes(self.executor)

    def _submit(self, batch: list[Item], inflight: dict, finished, source: collections.deque) -> bool:
        """Hand `batch` to a worker; False (batch put back at the front of `source`) if the pool broke."""
        try:
            fut = self.executor.submit(W.run_batch, batch)
        except BrokenProcessPool:
            source.extendleft(reversed(batch))
            return False
        inflight[fut] = batch
        fut.add_done_callback(finished.put)
        return True

    def _restart(self, inflight: dict, broken: list) -> None:
        """A worker died: every future of the old pool fails; start a new pool."""
        self.restarts += 1
        self.start_failures = 0 if self.started else self.start_failures + 1
        if self.start_failures >= MAX_START_FAILURES:
            raise JobError(f"worker processes die as they start, before any work ({self.start_failures} pools in a "
                           "row; their own error output is above). Spawned workers import the main module again: "
                           "code that starts a job from a script must sit under `if __name__ == \"__main__\":`")
        if self.restarts > MAX_RESTARTS_WITHOUT_RESULT:
            raise JobError(f"worker processes died {self.restarts - 1} times in a row without finishing any "
                           "work (see the errors above: do they crash as they start?)")
        self._shutdown(kill=True)  # never wait on the old futures: they may never finish
        broken.extend(inflight.pop(fut) for fut in list(inflight))
        self._start()

    def _shutdown(self, kill: bool) -> None:
        ex, self.executor = self.executor, None
        if ex is None:
            return
        procs, writer = _worker_processes(ex), _result_writer(ex)
        if not kill:  # let idle workers exit, but never wait on a wedged one for good
            ex.shutdown(wait=False)
            deadline = time.monotonic() + SHUTDOWN_GRACE_SECONDS
            while procs and deadline > time.monotonic():
                exited = mp.connection.wait([p.sentinel for p in procs], timeout=deadline - time.monotonic())
                procs = [p for p in procs if p.sentinel not in exited]
        _unstick(procs, writer)  # so that joining the executor's thread below cannot hang
        ex.shutdown(wait=True, cancel_futures=True)

    def close(self, terminate: bool = False) -> None:
        """Stop the workers: with `terminate` at once (the job stops); else let them finish, but
        do not wait for workers still starting -- there is no work left for them."""
        self._closed.set()
        self._shutdown(kill=terminate or (self.executor is not None and self.ready < self.children))


def _watch_main(pool_ref, closed: threading.Event) -> None:
    """The watchdog of a pool's own items (`Pool._run_here`): an item this process has worked on
    for `item_timeout` cannot be stopped from here (a thread cannot interrupt native code), so
    `on_main_timeout` records it and ends the run. Holds the pool weakly; ends with `close`."""
    pool = pool_ref()
    step = min(5.0, max(0.05, pool.item_timeout / 4)) if pool is not None else 0.0
    del pool
    while step and not closed.wait(step):
        pool = pool_ref()
        if pool is None:
            return
        cur = pool.main_item
        if cur is not None and time.monotonic() - cur[1] >= pool.item_timeout and cur is pool.main_item:
            pool.on_main_timeout(cur[0], time.monotonic() - cur[1])
        del pool


def stall_message(seconds: float, inflight: dict, procs: list) -> tuple[str, dict]:
    """(message, log fields) of a pool waiting `seconds` for any result: the items in flight (at
    most 5 named) and the workers' pids (for ``kill -USR2``)."""
    keys = [it.key for batch in inflight.values() for it in batch]
    pids = sorted(p.pid for p in procs if p.pid is not None)
    named = ", ".join(keys[:5]) + (f" and {len(keys) - 5} more" if len(keys) > 5 else "")
    return (f"no result from the worker processes for {seconds:.0f} s; in flight: {named or 'nothing'}",
            {"in_flight": keys[:50], "worker_pids": pids, "seconds": round(seconds)})


def _worker_processes(executor) -> list:
    """`executor`'s worker processes (multiprocessing.Process; none once it is shut down)."""
    return list((getattr(executor, "_processes", None) or {}).values())


def _result_writer(executor):
    """This process's write end of `executor`'s result pipe (None where CPython has none)."""
    return getattr(getattr(executor, "_result_queue", None), "_writer", None)


def _unstick(procs: list, writer) -> None:
    """Kill `procs` (every worker of an executor), wait for them, then close `writer`: with no
    writer left, the executor's thread reads the pipe's end instead of waiting for the rest of a
    half-written result, and the executor breaks (its futures fail with BrokenProcessPool, as
    after any death) or finishes its shutdown."""
    for proc in procs:  # SIGKILL: a worker in native code may not honour SIGTERM soon
        try:
            proc.kill()
        except (OSError, ValueError, AttributeError):
            pass
    alive = [p.sentinel for p in procs]
    deadline = time.monotonic() + SHUTDOWN_GRACE_SECONDS
    while alive and deadline > time.monotonic():
        exited = mp.connection.wait(alive, timeout=deadline - time.monotonic())
        alive = [s for s in alive if s not in exited]
    if writer is not None:
        writer.close()
