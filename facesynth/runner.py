"""The job runner every stage runs on: manifest -> shards -> workers -> per-shard writers.

Layout of a job's output folder::

    out/
      config.resolved.yaml          (written by the CLI)
      shards/plan.json              item count, shard count, manifest fingerprint
      shards/shard-00003.lock       flock: one process per shard at a time
      shards/shard-00003.journal.jsonl   append-only: one JSON line per finished item
      shards/shard-00003.done.json  counts, failures, seconds, versions: the shard is finished
      shards/tmp-00003/             scratch for atomic writes; deleted when the shard starts
      ...                           whatever the stage's ShardWriter writes

A killed shard resumes from its journal (items journaled are not redone; the writer's
`resume` restores its state); a finished shard is skipped. With ``workers: N`` the items are
processed by N processes, each set up once (`Stage.setup_worker`): N - 1 spawned workers and
the main process, which alone writes outputs and the journal (so a shard's files have one
writer) and works on items itself when it has nothing to write. A worker that dies is replaced
and the item that killed it is failed (``worker_crashed``); the job goes on.
"""

from __future__ import annotations

import collections
import errno
import fcntl
import json
import multiprocessing as mp
import os
import platform
import queue
import shutil
import signal
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from . import __version__
from . import io as fio
from .config import Field, settings_class
from .digest import keys_sha256
from .errors import ConfigError, ItemError, JobError
from .manifest import Item
from .shards import plan, shard_bounds

RUN_SCHEMA = {
    "run": {
        "workers": Field(None, int, "processes working on items, the main one included (default: the CPU cores "
                         "available to this job)",
                         nullable=True, check=lambda v: None if v is None or v >= 1 else "must be >= 1"),
        "num_shards": Field(None, int, "split the manifest into this many shards (default: from "
                            "SLURM_ARRAY_TASK_COUNT, else ceil(items / shard_size))", nullable=True),
        "shard_index": Field(None, int, "run only this shard (default: SLURM_ARRAY_TASK_ID - MIN, "
                             "else every shard)", nullable=True),
        "shard_size": Field(1000, int, "items per shard when num_shards is not set",
                            check=lambda v: None if v >= 1 else "must be >= 1"),
        "overwrite": Field(False, bool, "redo finished shards and items instead of resuming"),
        "retry_failed": Field(False, bool, "on resume, retry items that failed before"),
        "max_failure_rate": Field(0.5, float, "fail the job when more than this fraction of items "
                                  "fail (checked after 20 items); 1.0 disables",
                                  check=lambda v: None if 0.0 <= v <= 1.0 else "must be in [0, 1]"),
        "quiet": Field(False, bool, "no progress bar"),
        "log_json": Field(False, bool, "structured JSON log lines on stderr (for cluster logs)"),
    }
}
RunSettings = settings_class("run", RUN_SCHEMA["run"])

MIN_ITEMS_FOR_FAILURE_RATE = 20


@dataclass
class Result:
    """What a stage produced for one item.

    Attributes:
        record: JSON-serialisable fields; journaled and handed to the writer's `close`.
        blobs: encoded outputs (name -> bytes) for the shard writer to persist.
    """

    record: dict
    blobs: dict = field(default_factory=dict)


class ShardWriter:
    """Persists one shard's results; runs in the main process. Override what you need."""

    def resume(self, records: list[dict]) -> None:
        """Restore state from records journaled before an interruption."""

    def write(self, item: Item, result: Result) -> dict:
        """Persist `result.blobs`; return extra fields to store in the item's journal record."""
        return {}

    def close(self, records: list[dict]) -> None:
        """All OK records of the shard, manifest order: write per-shard files atomically."""


class Stage:
    """One kind of per-item work. Instances are pickled to worker processes: keep state plain
    until `setup_worker`, which loads heavy things once per process."""

    name = "stage"
    #: False for per-item code that may take the interpreter down with it (an untrusted native
    #: decoder, say): the main process then only writes, and only workers, replaceable, process.
    main_process_works = True

    def __init__(self, config: dict):
        self.config = config

    def setup_worker(self) -> None:
        """Load models, tables, ... (called once in each worker process)."""

    def process(self, item: Item) -> Result:
        """Do the work for one item; raise ItemError(code, message) when it fails."""
        raise NotImplementedError(f"{type(self).__name__}.process")

    def make_writer(self, out_dir: Path, shard: int) -> ShardWriter:
        """The writer of shard `shard` (default: journal only)."""
        return ShardWriter()

    def versions(self) -> dict:
        """Model checksums etc. recorded in each done.json."""
        return {}


@dataclass
class JobSummary:
    """Totals of one `run_job` call (shards skipped as finished count in `skipped`)."""

    total: int = 0
    done: int = 0
    skipped: int = 0
    failed: int = 0
    shards_run: int = 0
    shards_skipped: int = 0
    shards_locked: list = field(default_factory=list)
    failure_counts: dict = field(default_factory=dict)
    failures: list = field(default_factory=list)
    records: list = field(default_factory=list)
    seconds: float = 0.0

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("total", "done", "skipped", "failed", "shards_run",
                                             "shards_skipped", "shards_locked", "failure_counts", "seconds")}
        d["text"] = self.text()
        return d

    def text(self) -> str:
        """The closing summary printed by the CLI."""
        s = (f"{self.done} done, {self.skipped} skipped (already finished), {self.failed} failed "
             f"of {self.total} items in {self.seconds:.1f} s")
        if self.shards_locked:
            s += f"; shards {self.shards_locked} were locked by another process and left to it"
        if self.failure_counts:
            top = sorted(self.failure_counts.items(), key=lambda kv: -kv[1])[:5]
            s += "\ntop failure reasons: " + ", ".join(f"{c} ({n})" for c, n in top)
        return s


# --------------------------------------------------------------------------- logging

class _Log:
    def __init__(self, json_lines: bool, quiet: bool):
        self.json_lines = json_lines
        self.quiet = quiet

    def event(self, event: str, message: str, **fields: Any) -> None:
        if self.json_lines:
            rec = {"time": round(time.time(), 3), "event": event, "message": message, **fields}
            print(json.dumps(rec, default=str), file=sys.stderr, flush=True)
        elif event == "warning" or (event == "job_start" and not self.quiet):
            # per-shard events only in JSON logs: the progress bar already shows them
            from tqdm import tqdm

            tqdm.write(f"facesynth: {message}", file=sys.stderr)


# --------------------------------------------------------------------------- workers

_STAGE: Stage | None = None


def _bind(stage: Stage) -> None:
    global _STAGE
    _pin_threads()
    _STAGE = stage


def _worker_init(stage: Stage) -> None:
    _bind(stage)
    stage.setup_worker()


class WorkerSetupError(Exception):
    """A worker process's `Stage.setup_worker` failed (raised to the main process with each batch)."""


_SETUP_DONE = False


def _child_init(stage: Stage) -> None:
    """Initializer of a worker process: cannot fail (set-up errors come back with the first batch)."""
    # Ctrl-C reaches the whole process group: the main process alone handles it (and stops
    # the workers), so the terminal shows one message, not a traceback per worker
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _bind(stage)


def _child_setup() -> None:
    global _SETUP_DONE
    if not _SETUP_DONE:
        assert _STAGE is not None
        try:
            _STAGE.setup_worker()
        except Exception as e:
            raise WorkerSetupError(f"{type(e).__name__}: {e}") from None
        _SETUP_DONE = True


def _pin_threads() -> None:
    """One thread per worker: the pool gives the parallelism."""
    try:
        import cv2

        cv2.setNumThreads(1)
    except Exception:
        pass


def _run_item(item: Item) -> tuple:
    assert _STAGE is not None
    try:
        res = _STAGE.process(item)
        return (item.key, "ok", res)
    except ItemError as e:
        return (item.key, "failed", e.code, e.message)
    except MemoryError:
        return (item.key, "failed", "out_of_memory", f"{item.path}: out of memory")
    except Exception as e:  # a bug or an odd input must not kill the shard
        tb = traceback.extract_tb(e.__traceback__)
        where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
        return (item.key, "failed", "error", f"{type(e).__name__}: {e}{where}")


def _run_batch(items: list[Item]) -> list[tuple]:
    _child_setup()
    return [_run_item(it) for it in items]


WORKER_CRASHED = "worker_crashed"
MAX_RESTARTS_WITHOUT_RESULT = 3
MAX_START_FAILURES = 2  # pools in a row whose every worker died before it could start


class _Pool:
    """Items -> results (unordered), with `workers` processes doing the work.

    One worker: everything in this process. N > 1: N - 1 spawned worker processes, set up once
    per job, plus this process, which between writing results works on an item itself whenever
    every worker has work queued and no result is waiting -- N busy processes on N cores rather
    than N + 1 competing for them (unless the stage sets ``main_process_works = False``).

    A worker process that dies (a crash in native code, the OOM killer) does not hang or stop
    the job: the pool is restarted, the items that were in flight are retried one at a time,
    and the one that kills a worker on its own is failed as ``worker_crashed``.
    """

    def __init__(self, stage: Stage, workers: int):
        self.stage = stage
        self.workers = workers
        self.executor = None
        self.restarts = 0
        self.start_failures = 0
        self.started = False  # a worker of the current pool came up
        self.main_works = workers <= 1 or stage.main_process_works
        if workers > 1:
            for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ.setdefault(var, "1")
            self._start()  # the workers set up while this process does
        if self.main_works:
            _worker_init(stage)

    def _start(self) -> None:
        n = self.workers - 1 if self.main_works else self.workers
        self.executor = ProcessPoolExecutor(n, mp_context=mp.get_context("spawn"), initializer=_child_init,
                                            initargs=(self.stage,))
        self.children = n
        self.started = False
        for _ in range(n):  # processes start on demand: start (and set up) them all now
            self.executor.submit(_child_setup).add_done_callback(self._warmed_up)

    def _warmed_up(self, fut) -> None:
        # a worker ran its first task: it imported, unpickled the stage and started (its set-up
        # errors, if any, come back with its first batch)
        if not fut.cancelled() and not isinstance(fut.exception(), BrokenProcessPool):
            self.started = True

    def map(self, items: list[Item]) -> Iterator[tuple]:
        if self.executor is None:
            for it in items:
                yield _run_item(it)
            return
        todo = collections.deque(items)
        suspects: collections.deque = collections.deque()  # in flight when a worker died
        inflight: dict = {}  # future -> its items
        finished: "queue.SimpleQueue" = queue.SimpleQueue()
        queued_per_worker = 2  # one running, one waiting: a worker never idles for want of work
        while todo or suspects or inflight:
            if suspects:  # one at a time, so a crash names its item
                if not inflight and not self._submit([suspects.popleft()], inflight, finished, suspects):
                    self._restart(inflight, [])
            else:
                while todo and len(inflight) < queued_per_worker * self.children:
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
                    yield _run_item(todo.popleft())
                    continue
                if not inflight:  # the pool was just restarted: submit again
                    continue
                done.append(finished.get())
            broken = []
            for fut in done:
                batch = inflight.pop(fut, None)
                if batch is None:  # of a pool restarted since; its items are suspects already
                    continue
                try:
                    results = fut.result()
                    self.restarts = 0
                    yield from results
                except BrokenProcessPool:
                    broken.append(batch)
                except WorkerSetupError as e:
                    raise JobError(f"a worker process could not set up ({e}); nothing of this shard's "
                                   "remaining work was done: fix it and rerun to resume") from None
                except Exception as e:  # e.g. a result that cannot be pickled
                    for it in batch:
                        yield (it.key, "failed", "error", f"{type(e).__name__} returning the result: {e}")
            if broken:
                alone = len(broken) == 1 and len(broken[0]) == 1 and not inflight
                self._restart(inflight, broken)
                if alone:
                    self.restarts = 0  # the restart named its item: progress
                    it = broken[0][0]
                    yield (it.key, "failed", WORKER_CRASHED,
                           f"{it.path}: the worker process died while working on it (a crash in native "
                           "code or the out-of-memory killer); the other items went on")
                else:
                    suspects.extend(it for batch in broken for it in batch)

    def _submit(self, batch: list[Item], inflight: dict, finished, source: collections.deque) -> bool:
        """Hand `batch` to a worker; False (batch put back at the front of `source`) if the pool broke."""
        try:
            fut = self.executor.submit(_run_batch, batch)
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
        for fut in list(inflight):
            try:
                fut.result()
            except Exception:
                pass
            broken.append(inflight.pop(fut))
        self._shutdown(terminate=True)
        self._start()

    def _shutdown(self, terminate: bool) -> None:
        ex, self.executor = self.executor, None
        if ex is None:
            return
        if terminate:
            for proc in list((getattr(ex, "_processes", None) or {}).values()):
                proc.terminate()
        ex.shutdown(wait=True, cancel_futures=terminate)

    def close(self, terminate: bool = False) -> None:
        self._shutdown(terminate)


def default_workers() -> int:
    """CPU cores this process may use (SLURM_CPUS_PER_TASK when set)."""
    env = os.environ.get("SLURM_CPUS_PER_TASK")
    if env and env.isdigit():
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


# --------------------------------------------------------------------------- shard files

def shard_name(shard: int) -> str:
    return f"shard-{shard:05d}"


class _ShardFiles:
    def __init__(self, out_dir: Path, shard: int):
        self.dir = out_dir / "shards"
        self.shard = shard
        name = shard_name(shard)
        self.lock_path = self.dir / f"{name}.lock"
        self.journal = self.dir / f"{name}.journal.jsonl"
        self.done = self.dir / f"{name}.done.json"
        self.tmp = self.dir / f"tmp-{shard:05d}"
        self._lock_fd: int | None = None

    def try_lock(self) -> bool:
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            return False
        os.ftruncate(fd, 0)
        os.write(fd, f"{platform.node()} {os.getpid()}\n".encode())
        self._lock_fd = fd
        return True

    def unlock(self) -> None:
        if self._lock_fd is not None:
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            os.close(self._lock_fd)
            self._lock_fd = None

    def holder(self) -> str:
        try:
            return self.lock_path.read_text().strip() or "another process"
        except OSError:
            return "another process"


def read_journal(path: Path) -> list[dict]:
    """Records of a journal; a last line cut by a kill is dropped (and truncated away)."""
    if not path.exists():
        return []
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end < len(data):  # partial last line from a killed write
        with open(path, "r+b") as f:
            f.truncate(end)
    out = []
    for line in data[:end].splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _check_plan(shard_dir: Path, items: list[Item], num_shards: int, overwrite: bool) -> None:
    """Refuse to resume into a folder made from another manifest or shard count."""
    want = {"items": len(items), "num_shards": num_shards, "keys_sha256": keys_sha256(it.key for it in items)[:16]}
    p = shard_dir / "plan.json"
    if p.exists() and not overwrite:
        try:
            have = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            have = None
        if have is not None and {k: have.get(k) for k in want} != want:
            raise ConfigError(
                f"{shard_dir.parent} holds a run over a different manifest or shard count "
                f"(had {have.get('items')} items in {have.get('num_shards')} shards, now {len(items)} in "
                f"{num_shards}); resume needs the same manifest and shards: use --overwrite or a new --out")
    if not p.exists() or overwrite:
        fio.atomic_write_text(p, json.dumps(want, indent=1) + "\n")


def _system_error(e: OSError, where: str) -> JobError:
    what = {errno.ENOSPC: "disk full", errno.EDQUOT: "disk quota exceeded",
            errno.EACCES: "permission denied", errno.EROFS: "read-only filesystem",
            errno.EPERM: "operation not permitted"}.get(e.errno, e.strerror or type(e).__name__)
    name = f" ({e.filename})" if getattr(e, "filename", None) else ""
    return JobError(f"{what} while {where}{name}. Finished items are kept; fix it and rerun the "
                    "same command to resume.")


# --------------------------------------------------------------------------- the job

def run_job(stage: Stage, items: list[Item], out_dir: str | os.PathLike, run_cfg: dict | None = None,
            progress: bool = True) -> JobSummary:
    """Run `stage` over `items`, sharded, resumable, with `run_cfg` (the ``run`` section).

    Returns a JobSummary; item failures are counted, not raised. Raises ConfigError for a bad
    plan, JobError for system errors or a failure rate above ``run.max_failure_rate``.
    """
    cfg = RunSettings.from_config(run_cfg).to_config()
    out = Path(out_dir)
    log = _Log(bool(cfg["log_json"]), bool(cfg["quiet"]) or not progress)
    t0 = time.time()
    num_shards, todo = plan(len(items), cfg["num_shards"], cfg["shard_index"], cfg["shard_size"])
    try:
        (out / "shards").mkdir(parents=True, exist_ok=True)
        _check_plan(out / "shards", items, num_shards, bool(cfg["overwrite"]))
    except OSError as e:
        raise _system_error(e, f"creating the output folder {out}") from None
    bounds = shard_bounds(len(items), num_shards)
    summary = JobSummary(total=sum(bounds[i][1] - bounds[i][0] for i in todo))
    log.event("job_start", f"{stage.name}: {summary.total} items in {len(todo)} of {num_shards} shards -> {out}",
              stage=stage.name, items=summary.total, shards=todo if len(todo) <= 50 else len(todo),
              num_shards=num_shards)

    pool: _Pool | None = None
    workers = cfg["workers"] or default_workers()
    bar = None
    if progress and not cfg["quiet"] and not cfg["log_json"]:
        from tqdm import tqdm

        bar = tqdm(total=summary.total, unit="img", desc=stage.name, dynamic_ncols=True, smoothing=0.05)
    try:
        for shard in todo:
            s, e = bounds[shard]
            files = _ShardFiles(out, shard)
            if not files.try_lock():
                summary.shards_locked.append(shard)
                log.event("warning", f"shard {shard} is being processed by {files.holder()}; skipping it",
                          shard=shard)
                if bar is not None:
                    bar.total -= e - s
                    bar.refresh()
                continue
            try:
                if files.done.exists() and not cfg["overwrite"]:
                    summary.shards_skipped += 1
                    summary.skipped += e - s
                    summary.records.extend(r for r in read_journal(files.journal) if r.get("status") == "ok")
                    if bar is not None:
                        bar.update(e - s)
                    log.event("shard_skipped", f"shard {shard} already finished", shard=shard)
                    continue
                if pool is None:
                    pool = _Pool(stage, min(workers, max(1, summary.total)))
                _run_shard(stage, items[s:e], out, files, cfg, pool, summary, bar, log)
            finally:
                files.unlock()
    except KeyboardInterrupt:
        if pool is not None:
            pool.close(terminate=True)
            pool = None
        raise JobError("interrupted; finished items are kept: rerun the same command to resume") from None
    except BaseException:
        if pool is not None:
            pool.close(terminate=True)
            pool = None
        raise
    finally:
        if pool is not None:
            pool.close()
        if bar is not None:
            bar.close()
        fio.set_temp_dir(None)
    summary.seconds = time.time() - t0
    log.event("job_done", summary.text().replace("\n", "; "), **summary.to_dict())
    return summary


def _run_shard(stage: Stage, items: list[Item], out: Path, files: _ShardFiles, cfg: dict, pool: _Pool,
               summary: JobSummary, bar, log: _Log) -> None:
    t0 = time.time()
    shard = files.shard
    try:
        if cfg["overwrite"]:
            files.done.unlink(missing_ok=True)
            files.journal.unlink(missing_ok=True)
        shutil.rmtree(files.tmp, ignore_errors=True)  # partial writes of a killed run
        fio.set_temp_dir(files.tmp)
        journal = read_journal(files.journal)
    except OSError as e:
        raise _system_error(e, f"preparing shard {shard}") from None
    order = {it.key: i for i, it in enumerate(items)}
    finished: dict[str, dict] = {}
    for r in journal:
        if r.get("key") in order and not (cfg["retry_failed"] and r.get("status") == "failed"):
            finished[r["key"]] = r
    ok_prev = [r for r in finished.values() if r.get("status") == "ok"]
    writer = stage.make_writer(out, shard)
    try:
        writer.resume(ok_prev)
    except OSError as e:
        raise _system_error(e, f"resuming shard {shard}") from None
    pending = [it for it in items if it.key not in finished]
    resumed = len(items) - len(pending)
    summary.skipped += resumed
    summary.shards_run += 1
    if bar is not None and resumed:
        bar.update(resumed)
    log.event("shard_start", f"shard {shard}: {len(pending)} items to do"
              + (f", {resumed} resumed from its journal" if resumed else ""), shard=shard,
              pending=len(pending), resumed=resumed)
    by_key = {it.key: it for it in pending}
    last_log = time.time()
    try:
        jf = open(files.journal, "a", encoding="utf-8")
    except OSError as e:
        raise _system_error(e, f"opening the journal of shard {shard}") from None
    with jf:
        n_since_sync = 0
        for res in pool.map(pending):
            key, status = res[0], res[1]
            item = by_key[key]
            if status == "ok":
                result: Result = res[2]
                try:
                    extra = writer.write(item, result) or {}
                except OSError as e:
                    raise _system_error(e, f"writing the outputs of {key!r} in shard {shard}") from None
                rec = {"key": key, "status": "ok", **result.record, **extra}
                summary.done += 1
            else:
                rec = {"key": key, "status": "failed", "code": res[2], "message": res[3]}
                summary.failed += 1
                summary.failure_counts[res[2]] = summary.failure_counts.get(res[2], 0) + 1
                summary.failures.append(rec)
            finished[key] = rec
            try:
                jf.write(json.dumps(rec, default=str) + "\n")
                jf.flush()  # survives a kill of this process; fsync below guards power loss
                n_since_sync += 1
                if n_since_sync >= 256:
                    os.fsync(jf.fileno())
                    n_since_sync = 0
            except OSError as e:
                raise _system_error(e, f"writing the journal of shard {shard}") from None
            if bar is not None:
                bar.update(1)
                if summary.failed:
                    bar.set_postfix(failed=summary.failed, refresh=False)
            if log.json_lines and time.time() - last_log > 30:
                last_log = time.time()
                log.event("progress", f"shard {shard}: {summary.done} done, {summary.failed} failed",
                          shard=shard, done=summary.done, failed=summary.failed)
            _check_failure_rate(summary, cfg)
        try:
            os.fsync(jf.fileno())
        except OSError as e:
            raise _system_error(e, f"writing the journal of shard {shard}") from None
    records = sorted(finished.values(), key=lambda r: order[r["key"]])
    ok = [r for r in records if r.get("status") == "ok"]
    failed = [r for r in records if r.get("status") == "failed"]
    try:
        writer.close(ok)
        reasons = collections.Counter(r.get("code") for r in failed)
        done = {
            "shard": shard, "stage": stage.name, "items": len(items), "done": len(ok), "failed": len(failed),
            "failure_counts": dict(reasons), "failures": [{k: r.get(k) for k in ("key", "code", "message")}
                                                         for r in failed],
            "seconds": round(time.time() - t0, 3), "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "versions": {"facesynth": __version__, "python": platform.python_version(), **_lib_versions(),
                         **stage.versions()},
        }
        fio.atomic_write_text(files.done, json.dumps(done, indent=1, default=str) + "\n")
        shutil.rmtree(files.tmp, ignore_errors=True)
    except OSError as e:
        raise _system_error(e, f"finishing shard {shard}") from None
    finally:
        fio.set_temp_dir(None)
    summary.records.extend(ok)
    log.event("shard_done", f"shard {shard} finished: {len(ok)} ok, {len(failed)} failed",
              shard=shard, done=len(ok), failed=len(failed), seconds=done["seconds"])


def _check_failure_rate(summary: JobSummary, cfg: dict) -> None:
    n = summary.done + summary.failed
    rate = cfg["max_failure_rate"]
    if rate < 1.0 and n >= MIN_ITEMS_FOR_FAILURE_RATE and summary.failed / n > rate:
        top = ", ".join(f"{c} ({k})" for c, k in collections.Counter(summary.failure_counts).most_common(3))
        example = summary.failures[-1]["message"] if summary.failures else ""
        raise JobError(f"{summary.failed} of {n} items failed (> run.max_failure_rate = {rate}); "
                       f"most common: {top}; e.g. {example}. Check --root and the manifest; "
                       "raise --max-failure-rate to go on anyway.")


def _lib_versions() -> dict:
    out = {}
    for mod in ("numpy", "cv2"):
        try:
            out[mod] = __import__(mod).__version__
        except Exception:
            pass
    return out
