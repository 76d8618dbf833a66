"""`run_job`: a stage over a manifest, sharded, resumable, on a pool of workers."""

from __future__ import annotations

import collections
import contextlib
import errno
import functools
import json
import os
import pickle
import platform
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

from .. import __version__
from .. import io as fio
from ..errors import ItemError, JobError, JobInterrupted
from ..manifest import Item
from ..shards import plan, shard_bounds
from . import worker as W
from .files import ProcessScratch, ShardFiles, check_output_keys, check_plan, latest_records, read_journal, sweep
from .pool import Pool, default_workers
from .stage import Result, RunSettings, Stage
from .summary import MB, JobSummary, Log

MIN_ITEMS_FOR_FAILURE_RATE = 20


class _Terminated(KeyboardInterrupt):
    """SIGTERM (a scheduler's preemption or time limit, a plain `kill`): stop like Ctrl-C."""


@contextlib.contextmanager
def _stop_on_sigterm():
    """While the job runs, SIGTERM raises `_Terminated` in the main thread (where SIGINT raises
    KeyboardInterrupt), so both stop the job cleanly: workers killed, the journal intact."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise _Terminated(signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _system_error(e: OSError, where: str) -> JobError:
    what = {errno.ENOSPC: "disk full", errno.EDQUOT: "disk quota exceeded",
            errno.EACCES: "permission denied", errno.EROFS: "read-only filesystem",
            errno.EPERM: "operation not permitted"}.get(e.errno, e.strerror or type(e).__name__)
    name = f" ({e.filename})" if getattr(e, "filename", None) else ""
    return JobError(f"{what} while {where}{name}. Finished items are kept; fix it and rerun the "
                    "same command to resume.")


def _write_resolved_config(stage: Stage, out: Path) -> None:
    """``<out>/config.resolved.yaml`` for a stage whose outputs go to `out` -- only once the
    folder has accepted the run (a refused resume leaves the old one as it was)."""
    io_cfg = stage.config.get("io") if isinstance(stage.config, dict) else None
    if isinstance(io_cfg, dict) and io_cfg.get("out") and os.path.realpath(io_cfg["out"]) == os.path.realpath(out):
        from ..config import dump_config

        dump_config(stage.config, out / "config.resolved.yaml")


def _wait_for(files: ShardFiles, log: Log, bar) -> bool:
    log.event("warning", f"shard {files.shard} is being processed by {files.holder()}; waiting for it",
              shard=files.shard)
    if bar is not None:
        bar.set_postfix(waiting_for=f"shard {files.shard}", refresh=True)
    return files.try_lock(wait=True)


def _needs_work(files: ShardFiles, cfg: dict) -> bool:
    done = files.read_done()
    return done is None or bool(cfg["overwrite"]) or bool(cfg["retry_failed"] and done.get("failed"))


def run_job(stage: Stage, items: list[Item], out_dir: str | os.PathLike, run_cfg: dict | None = None,
            progress: bool = True) -> JobSummary:
    """Run `stage` over `items`, sharded, resumable, with `run_cfg` (the ``run`` section).

    Returns a JobSummary; item failures are counted, not raised. Raises ConfigError for a job
    folder that cannot take this run (other manifest, shard count or output settings; items
    whose outputs would collide), JobError for system errors or a failure rate above
    ``run.max_failure_rate``, JobInterrupted for SIGINT / SIGTERM.
    """
    cfg = RunSettings.from_config(run_cfg).to_config()
    out = Path(out_dir)
    log = Log(bool(cfg["log_json"]), bool(cfg["quiet"]) or not progress)
    t0 = time.time()
    num_shards, todo = plan(len(items), cfg["num_shards"], cfg["shard_index"], cfg["shard_size"])
    try:
        (out / "shards").mkdir(parents=True, exist_ok=True)
        check_output_keys(stage, items, out)
        check_plan(out / "shards", stage, items, num_shards, bool(cfg["overwrite"]))
        _write_resolved_config(stage, out)
        sweep(out)
    except OSError as e:
        raise _system_error(e, f"creating the output folder {out}") from None
    bounds = shard_bounds(len(items), num_shards)
    summary = JobSummary(total=sum(bounds[i][1] - bounds[i][0] for i in todo))
    log.event("job_start", f"{stage.name}: {summary.total} items in {len(todo)} of {num_shards} shards -> {out}",
              stage=stage.name, items=summary.total, shards=todo if len(todo) <= 50 else len(todo),
              num_shards=num_shards)

    pool: Pool | None = None
    scratch: ProcessScratch | None = None
    workers = cfg["workers"] or default_workers()
    bar = None
    if progress and not cfg["quiet"] and not cfg["log_json"]:
        from tqdm import tqdm

        bar = tqdm(total=summary.total, unit="img", desc=stage.name, dynamic_ncols=True, smoothing=0.05)
    try:
        with _stop_on_sigterm():
            for shard in todo:
                s, e = bounds[shard]
                files = ShardFiles(out, shard)
                if not files.try_lock() and not (cfg["wait_locked"] and _wait_for(files, log, bar)):
                    summary.shards_locked.append(shard)
                    log.event("warning", f"shard {shard} is being processed by {files.holder()}; skipping it",
                              shard=shard)
                    if bar is not None:
                        bar.total -= e - s
                        bar.refresh()
                    continue
                try:
                    if not _needs_work(files, cfg):
                        _skip_shard(files, summary, log)
                        if bar is not None:
                            bar.update(e - s)
                        continue
                    if pool is None:  # the first shard with work: set up for it and the ones after it
                        rest = [i for i in todo[todo.index(shard) + 1:] if _needs_work(ShardFiles(out, i), cfg)]
                        scratch, pool = _start_work(stage, [it for i in [shard] + rest
                                                            for it in items[bounds[i][0]:bounds[i][1]]],
                                                    out, min(workers, max(1, summary.total)), cfg["item_timeout"])
                        pool.on_stall = functools.partial(log.event, "warning")
                    _run_shard(stage, items[s:e], out, files, cfg, pool, summary, bar, log)
                finally:
                    files.unlock()
    except KeyboardInterrupt as e:
        if pool is not None:
            pool.close(terminate=True)
            pool = None
        sig = signal.SIGTERM if isinstance(e, _Terminated) else signal.SIGINT
        raise JobInterrupted(int(sig), ("stopped by SIGTERM" if sig == signal.SIGTERM else "interrupted")
                             + "; finished items are kept: rerun the same command to resume") from None
    except BaseException:
        if pool is not None:
            pool.close(terminate=True)
            pool = None
        raise
    finally:
        if pool is not None:
            summary.peak_rss_workers = pool.peak_rss_workers
            pool.close()
        if scratch is not None:
            scratch.remove()
        if bar is not None:
            bar.close()
        fio.set_temp_dir(None)
    summary.peak_rss_main = W.peak_rss()
    summary.seconds = time.time() - t0
    log.event("job_done", summary.text().replace("\n", "; "), **summary.to_dict())
    if cfg["max_failure_rate"] < 1.0 and summary.failed_now and not summary.done and not summary.skipped:
        # too few items for the rate to judge, but none worked: a pipeline must not go on as if it had
        raise JobError(_failure_text(summary, f"all {summary.failed_now} items tried failed")
                       + " Nothing else was lost: the journals keep each item's reason.")
    return summary


def _start_work(stage: Stage, items: list[Item], out: Path, workers: int,
                item_timeout: float = 0.0) -> tuple[ProcessScratch, Pool]:
    """This process's scratch folder, the stage prepared for `items`, and the pool. Workers
    load the stage pickled now, before any `setup_worker` (what that loads in this process is
    never shipped to them)."""
    try:
        scratch = ProcessScratch(out / "shards")
    except OSError as e:
        raise _system_error(e, f"creating a scratch folder in {out / 'shards'}") from None
    try:
        stage.prepare(items, scratch.dir)
        stage_file = None
        if workers > 1:
            stage_file = scratch.dir / "stage.pickle"
            fio.atomic_write_bytes(stage_file, pickle.dumps(stage, protocol=pickle.HIGHEST_PROTOCOL), fsync=False)
        return scratch, Pool(stage, workers, stage_file, item_timeout)
    except OSError as e:
        scratch.remove()
        raise _system_error(e, "preparing the work") from None
    except BaseException:
        scratch.remove()
        raise


def _skip_shard(files: ShardFiles, summary: JobSummary, log: Log) -> None:
    """A finished shard: count what it holds (its failures too) and keep its OK records."""
    done = files.read_done() or {}
    ok = [r for r in latest_records(read_journal(files.journal)).values() if r.get("status") == "ok"]
    summary.shards_skipped += 1
    summary.skipped += len(ok)
    summary.records.extend(ok)
    for f in done.get("failures", []):
        summary.add_failure({"status": "failed", **f}, before=True)
    shutil.rmtree(files.tmp, ignore_errors=True)  # left by a run killed after its done.json
    log.event("shard_skipped", f"shard {files.shard} already finished", shard=files.shard)


def _run_shard(stage: Stage, items: list[Item], out: Path, files: ShardFiles, cfg: dict, pool: Pool,
               summary: JobSummary, bar, log: Log) -> None:
    t0 = time.time()
    shard = files.shard
    try:
        if cfg["overwrite"]:
            files.journal.unlink(missing_ok=True)
        files.done.unlink(missing_ok=True)  # unfinished (again) until its new done.json
        shutil.rmtree(files.tmp, ignore_errors=True)  # partial writes of a killed run
        fio.set_temp_dir(files.tmp)
        journal = latest_records(read_journal(files.journal))
    except OSError as e:
        raise _system_error(e, f"preparing shard {shard}") from None
    order = {it.key: i for i, it in enumerate(items)}
    finished: dict[str, dict] = {}
    for key, r in journal.items():
        if key in order and not (cfg["retry_failed"] and r.get("status") == "failed"):
            finished[key] = r
    ok_prev = [r for r in finished.values() if r.get("status") == "ok"]
    writer = stage.make_writer(out, shard)
    try:
        writer.resume(ok_prev)
    except OSError as e:
        raise _system_error(e, f"resuming shard {shard}") from None
    pending = [it for it in items if it.key not in finished]
    resumed = len(items) - len(pending)
    summary.skipped += len(ok_prev)
    for r in finished.values():
        if r.get("status") == "failed":
            summary.add_failure(r, before=True)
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
        pool.on_main_timeout = functools.partial(_main_timed_out, jf, shard, log)
        for res in pool.map(pending):
            key, status = res[0], res[1]
            item = by_key[key]
            rec = None
            if status == "ok":
                result: Result = res[2]
                try:
                    extra = writer.write(item, result) or {}
                    rec = {"key": key, "status": "ok", **result.record, **extra}
                    summary.done += 1
                except ItemError as e:  # e.g. an output path through a symlink out of the folder
                    res = (key, "failed", e.code, e.message)
                except OSError as e:
                    raise _system_error(e, f"writing the outputs of {key!r} in shard {shard}") from None
            if rec is None:
                rec = {"key": key, "status": "failed", "code": res[2], "message": res[3]}
                summary.add_failure(rec)
            finished[key] = rec
            try:
                _journal(jf, rec)  # survives a kill of this process; fsync below guards power loss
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
            "peak_rss_mb": {"main": round(W.peak_rss() / MB, 1), "workers": round(pool.peak_rss_workers / MB, 1)},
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


def _journal(jf, rec: dict) -> None:
    """Append one item's record to its shard's open journal, flushed to the OS."""
    jf.write(json.dumps(rec, default=str) + "\n")
    jf.flush()


def _main_timed_out(jf, shard: int, log: Log, item: Item, seconds: float) -> None:
    """This process has worked on `item` for `run.item_timeout` seconds (native code spinning on
    it: nothing here can stop it): journal it as timed_out, say so, and end the run with exit
    code 3, so that a rerun resumes without it. Runs in the pool's watchdog thread while the
    main thread is stuck in the item (so it alone writes the journal); the shard's lock and
    scratch go with the process, its workers with it."""
    rec = {"key": item.key, "status": "failed", "code": W.TIMED_OUT,
           "message": f"{item.path}: still being worked on after {seconds:.0f} s (run.item_timeout) in the main "
                      "process, which cannot be stopped from inside; the run was ended to resume without it"}
    try:
        _journal(jf, rec)
        os.fsync(jf.fileno())
    except (OSError, ValueError):
        pass
    log.event("error", f"{item.key} has run for {seconds:.0f} s in the main process (run.item_timeout): "
              f"recorded as timed_out in shard {shard}; this run stops here (exit 3): rerun the same command to "
              "resume without it", shard=shard, key=item.key, seconds=round(seconds))
    try:
        sys.stderr.flush()
    finally:
        os._exit(3)


def _check_failure_rate(summary: JobSummary, cfg: dict) -> None:
    """Over the items tried in this run (failures carried over from earlier runs aside)."""
    n = summary.done + summary.failed_now
    rate = cfg["max_failure_rate"]
    if rate < 1.0 and n >= MIN_ITEMS_FOR_FAILURE_RATE and summary.failed_now / n > rate:
        raise JobError(_failure_text(summary, f"{summary.failed_now} of {n} items failed (> run.max_failure_rate "
                                              f"= {rate})") + " Raise --max-failure-rate to go on anyway.")


def _failure_text(summary: JobSummary, head: str) -> str:
    top = ", ".join(f"{c} ({k})" for c, k in collections.Counter(summary.failure_counts).most_common(3))
    example = summary.failures[-1]["message"] if summary.failures else ""
    return f"{head}; most common: {top}; e.g. {example}. Check --root and the manifest."


def _lib_versions() -> dict:
    out = {}
    for mod in ("numpy", "cv2"):
        try:
            out[mod] = __import__(mod).__version__
        except Exception:
            pass
    return out
