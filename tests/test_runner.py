"""Runner: sharding, failures, kill-and-resume, locking, system errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from facesynth.errors import ConfigError, JobError
from facesynth.runner import latest_records, read_journal, run_job
from facesynth.shards import plan, shard_bounds, slurm_shard

sys.path.insert(0, str(Path(__file__).parent))
import job_driver  # noqa: E402

DRIVER = Path(__file__).parent / "job_driver.py"


@pytest.mark.parametrize("n", [0, 1, 7, 100, 1001])
@pytest.mark.parametrize("k", [1, 2, 3, 10, 64])
def test_shards_partition_exactly(n, k):
    b = shard_bounds(n, k)
    covered = [i for s, e in b for i in range(s, e)]
    assert covered == list(range(n))
    assert b == shard_bounds(n, k)  # deterministic


def test_slurm_variables_honoured():
    assert slurm_shard({"SLURM_ARRAY_TASK_ID": "3", "SLURM_ARRAY_TASK_COUNT": "10"}) == (10, 3)
    assert slurm_shard({"SLURM_ARRAY_TASK_ID": "4", "SLURM_ARRAY_TASK_MIN": "1",
                        "SLURM_ARRAY_TASK_MAX": "10"}) == (10, 3)
    assert slurm_shard({}) == (None, None)
    env = {"SLURM_ARRAY_TASK_ID": "2", "SLURM_ARRAY_TASK_COUNT": "4"}
    assert plan(100, env=env) == (4, [2])
    assert plan(100, num_shards=5, shard_index=1, env=env) == (5, [1])  # explicit wins
    assert plan(2500, shard_size=1000, env={}) == (3, [0, 1, 2])
    with pytest.raises(ConfigError, match="outside"):
        plan(10, num_shards=3, shard_index=3, env={})


def test_failures_recorded_rest_complete(tmp_path):
    stage = job_driver.SlowStage({"fail_every": 4})
    s = run_job(stage, job_driver.items(40), tmp_path, {"workers": 2, "shard_size": 15,
                                                       "max_failure_rate": 1.0}, progress=False)
    assert s.failed == 10 and s.done == 30
    assert s.failure_counts == {"injected": 10}
    done = [json.loads(p.read_text()) for p in sorted((tmp_path / "shards").glob("*.done.json"))]
    assert sum(d["failed"] for d in done) == 10
    f0 = done[0]["failures"][0]
    assert f0["code"] == "injected" and "failure injected" in f0["message"]
    assert len(list((tmp_path / "items").rglob("*.txt"))) == 30
    assert "injected (10)" in s.text()


def test_two_workers_are_this_process_and_one_more(tmp_path):
    # --workers 2 on 2 cores: the main process works between writes, so 2 processes, not 3, compete
    # long enough that the spawned worker (~1 s to start) takes part on a slow machine too
    s = run_job(job_driver.SlowStage({"sleep": 0.02}), job_driver.items(200), tmp_path,
                {"workers": 2, "quiet": True}, progress=False)
    assert s.done == 200
    pids = {r["pid"] for r in s.records}
    assert os.getpid() in pids and len(pids) == 2


def test_a_dying_worker_fails_its_item_and_the_rest_complete(tmp_path):
    stage = job_driver.CrashingStage({"crash": [7, 23]})
    s = run_job(stage, job_driver.items(40), tmp_path, {"workers": 2, "shard_size": 20,
                                                       "max_failure_rate": 1.0}, progress=False)
    assert s.done == 38 and s.failed == 2
    assert s.failure_counts == {"worker_crashed": 2}
    assert sorted(f["key"] for f in s.failures) == ["subj2/item_7", "subj3/item_23"]
    assert "worker process died" in s.failures[0]["message"]
    assert os.getpid() not in {r["pid"] for r in s.records}  # main_process_works = False
    assert len(list((tmp_path / "items").rglob("*.txt"))) == 38
    keys = _journal_keys(tmp_path)
    assert len(keys) == 40 and len(set(keys)) == 40


def test_no_hang_when_a_worker_dies_while_sending_its_result(tmp_path):
    """A worker killed mid-write of its result left half a message in the executor's shared
    result pipe: the executor's thread waited for the rest for ever, never saw the death, and the
    job hung (about 1 in 20 chaos runs). Now the pool sees a dead worker that the executor has not
    noticed, kills the pool and goes on; the item is retried and done."""
    code = ("import sys, json; sys.path.insert(0, sys.argv[1]); import job_driver\n"
            "from pathlib import Path\nfrom facesynth.runner import run_job\n"
            "if __name__ == '__main__':\n"
            "    s = run_job(job_driver.HalfResultStage({'half': [5], 'once': sys.argv[3]}), job_driver.items(30),\n"
            "                Path(sys.argv[2]), {'workers': 3, 'quiet': True}, progress=False)\n"
            "    print(json.dumps({'done': s.done, 'failed': s.failed}))\n")
    out = tmp_path / "job"
    r = subprocess.run([sys.executable, "-c", code, str(DRIVER.parent), str(out), str(tmp_path / "died")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "died").exists(), "the worker never sent the marked result"
    assert json.loads(r.stdout.strip().splitlines()[-1]) == {"done": 30, "failed": 0}
    keys = _journal_keys(out)
    assert len(keys) == 30 and len(set(keys)) == 30


def test_a_long_wait_for_results_names_the_items_in_flight(tmp_path, monkeypatch, capsys):
    """A worker stuck on an item (a pathological image in native code) stalls its batch: after
    STALL_WARN_SECONDS without any result the job says which items and which pids, once a wait,
    and goes on waiting."""
    from facesynth.runner import pool as P

    monkeypatch.setattr(P, "STALL_WARN_SECONDS", 0.5)
    s = run_job(job_driver.CrashingStage({"sleep": 1.5}), job_driver.items(2), tmp_path,
                {"workers": 2, "shard_size": 2, "quiet": True}, progress=False)
    assert s.done == 2
    err = capsys.readouterr().err
    assert "no result from the worker processes for" in err and "subj0/item_0" in err, err
    assert "kill -USR2 " in err and "<pid>" not in err


def test_an_item_that_hangs_its_worker_fails_as_timed_out_and_the_rest_complete(tmp_path, capsys):
    """run.item_timeout: no result from any worker for that long and the workers are stopped; the
    items in flight are retried one at a time, and the one that stalls its worker alone twice
    fails as timed_out (a hang is not a crash: its own reason)."""
    t0 = time.monotonic()
    s = run_job(job_driver.CrashingStage({"hang": [3]}), job_driver.items(12), tmp_path,
                {"workers": 2, "shard_size": 12, "item_timeout": 1.5, "max_failure_rate": 1.0, "quiet": True},
                progress=False)
    assert s.done == 11 and s.failure_counts == {"timed_out": 1}, s.failure_counts
    assert s.failures[0]["key"] == "subj3/item_3" and "run.item_timeout" in s.failures[0]["message"]
    assert "stopping the workers" in capsys.readouterr().err
    assert time.monotonic() - t0 < 60
    keys = _journal_keys(tmp_path)
    assert len(keys) == 12 and len(set(keys)) == 12


def test_an_item_that_hangs_the_main_process_is_journaled_and_the_rerun_goes_on(tmp_path):
    """The main process's own items cannot be stopped from inside: after run.item_timeout its
    watchdog journals the item as timed_out and ends the run (exit 3); the rerun resumes
    without it and finishes the rest."""
    out = tmp_path / "job"
    cmd = _driver(out, 30, "--workers", "1", "--shard-size", "30", "--hang", "7", "--item-timeout", "1")
    t0 = time.monotonic()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 3, r.stderr
    assert time.monotonic() - t0 < 30
    assert "subj2/item_7 has run for" in r.stderr and "rerun the same command" in r.stderr
    rec = latest_records(read_journal(out / "shards" / "shard-00000.journal.jsonl"))["subj2/item_7"]
    assert rec["status"] == "failed" and rec["code"] == "timed_out"
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)  # it would hang again if retried
    assert r.returncode == 0, r.stderr
    assert "done=22" in r.stdout and "skipped=7" in r.stdout and "failed_before=1" in r.stdout, r.stdout
    keys = _journal_keys(out)
    assert len(set(keys)) == 30


def test_the_item_watchdog_ends_with_its_job(tmp_path):
    """The main process's watchdog thread must not outlive its job (it would keep the pool, and
    the stage's models, alive in a process that runs many jobs)."""
    import threading

    def watchdogs():
        return [t for t in threading.enumerate() if t.name == "facesynth-item-watchdog"]

    before = len(watchdogs())
    s = run_job(job_driver.SlowStage({}), job_driver.items(5), tmp_path, {"workers": 1, "item_timeout": 60,
                                                                         "quiet": True}, progress=False)
    assert s.done == 5
    deadline = time.monotonic() + 30
    while len(watchdogs()) > before and time.monotonic() < deadline:
        time.sleep(0.1)
    assert len(watchdogs()) == before


def test_a_worker_failing_its_setup_is_a_job_error(tmp_path):
    with pytest.raises(JobError, match="could not set up.*cannot load the models"):
        run_job(job_driver.CrashingStage({"fail_setup": True}), job_driver.items(10), tmp_path,
                {"workers": 2}, progress=False)


def test_workers_that_die_as_they_start_are_a_job_error(tmp_path):
    """Not an endless restart loop with every item failing: a clear error naming the usual cause."""
    with pytest.raises(JobError, match="die as they start.*__main__"):
        run_job(job_driver.StillbornStage({"sleep": 0.05}), job_driver.items(400), tmp_path, {"workers": 2},
                progress=False)


def test_max_failure_rate_fails_loudly(tmp_path):
    stage = job_driver.SlowStage({"fail_every": 1})
    with pytest.raises(JobError, match="max_failure_rate"):
        run_job(stage, job_driver.items(60), tmp_path, {"workers": 1, "max_failure_rate": 0.5},
                progress=False)


def test_a_small_job_in_which_every_item_fails_fails_loudly(tmp_path):
    """Under the rate's floor of items, a job in which nothing worked (a wrong --root, a manifest of
    the wrong files) still exits as a failure naming the reason, its journals kept; one item that
    worked, or run.max_failure_rate 1, lets it finish."""
    stage = job_driver.SlowStage({"fail_every": 1})
    with pytest.raises(JobError, match="all 5 items tried failed; most common: injected"):
        run_job(stage, job_driver.items(5), tmp_path / "a", {"workers": 1}, progress=False)
    assert list((tmp_path / "a").glob("shards/*.journal.jsonl"))
    s = run_job(stage, job_driver.items(5), tmp_path / "b", {"workers": 1, "max_failure_rate": 1.0}, progress=False)
    assert s.failed == 5 and s.done == 0
    s = run_job(job_driver.SlowStage({"fail_every": 2}), job_driver.items(5), tmp_path / "c", {"workers": 1},
                progress=False)
    assert s.done >= 1 and s.failed >= 1


def test_resume_skips_finished_and_overwrite_redoes(tmp_path):
    stage = job_driver.SlowStage({})
    run_job(stage, job_driver.items(30), tmp_path, {"workers": 1, "shard_size": 10}, progress=False)
    s = run_job(stage, job_driver.items(30), tmp_path, {"workers": 1, "shard_size": 10}, progress=False)
    assert s.done == 0 and s.skipped == 30 and s.shards_skipped == 3
    assert len(s.records) == 30
    s = run_job(stage, job_driver.items(30), tmp_path, {"workers": 1, "shard_size": 10, "overwrite": True},
                progress=False)
    assert s.done == 30


def test_resume_refuses_other_manifest(tmp_path):
    stage = job_driver.SlowStage({})
    run_job(stage, job_driver.items(30), tmp_path, {"workers": 1}, progress=False)
    with pytest.raises(ConfigError, match="different manifest"):
        run_job(stage, job_driver.items(31), tmp_path, {"workers": 1}, progress=False)


def _journal_keys(out: Path) -> list[str]:
    keys = []
    for j in sorted((out / "shards").glob("*.journal.jsonl")):
        keys += [r["key"] for r in read_journal(j)]
    return keys


def _pids_in_journal(out: Path) -> set[int]:
    """The processes that worked on the journaled items (job_driver records its pid)."""
    return {r["pid"] for j in (out / "shards").glob("*.journal.jsonl") for r in read_journal(j) if "pid" in r}


def test_kill_and_resume(tmp_path):
    out = tmp_path / "job"
    n = 300
    cmd = [sys.executable, str(DRIVER), str(out), str(n), "--sleep", "0.01", "--workers", "2",
           "--shard-size", "50"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    # kill once at least one shard is finished and another is under way
    while time.time() < deadline:
        done = list((out / "shards").glob("*.done.json")) if (out / "shards").exists() else []
        if len(done) >= 1 and len(_journal_keys(out)) > 60:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "job ended before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    finished_before = {p.name: p.stat().st_mtime_ns for p in (out / "shards").glob("*.done.json")}
    assert 1 <= len(finished_before) < 6

    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    # finished shards were not redone
    for name, mtime in finished_before.items():
        assert (out / "shards" / name).stat().st_mtime_ns == mtime
    assert len(list((out / "shards").glob("*.done.json"))) == 6
    keys = _journal_keys(out)
    assert len(keys) == n and len(set(keys)) == n  # every item exactly once
    files = sorted((out / "items").rglob("*"))
    outputs = [p for p in files if p.is_file()]
    assert len(outputs) == n
    assert not [p for p in outputs if p.name.startswith(".tmp-")]
    assert not list((out / "shards").glob("tmp-*"))
    for p in outputs:  # no partial file
        i = int(p.stem.rsplit("_", 1)[-1])
        assert p.read_bytes() == (f"item {i}\n" * 50).encode()


def test_ctrl_c_stops_cleanly_and_resumes(tmp_path):
    out = tmp_path / "job"
    cmd = [sys.executable, str(DRIVER), str(out), "200", "--sleep", "0.05", "--workers", "2",
           "--shard-size", "200"]
    # as from a terminal: a job started in the background of a non-interactive shell (a CI
    # runner's `cmd &`) inherits SIGINT ignored, and Python then keeps ignoring it
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 60
    while time.time() < deadline and len(_journal_keys(out) if (out / "shards").exists() else []) < 20:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal sends
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    keys = _journal_keys(out)
    assert len(keys) == 200 and len(set(keys)) == 200


def test_two_concurrent_runs_do_not_share_a_shard(tmp_path):
    out = tmp_path / "job"
    cmd = [sys.executable, str(DRIVER), str(out), "80", "--sleep", "0.02", "--workers", "1",
           "--shard-size", "80"]
    a = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 30
    while time.time() < deadline and not (out / "shards" / "shard-00000.journal.jsonl").exists():
        time.sleep(0.01)
    b = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    ao, ae = a.communicate(timeout=60)
    assert a.returncode == 0 and b.returncode == 0, (ae, b.stderr)
    assert "locked=[0]" in b.stdout and "done=0" in b.stdout
    assert "done=80" in ao
    keys = _journal_keys(out)
    assert len(keys) == 80 and len(set(keys)) == 80


def test_permission_denied_is_a_clear_job_error(tmp_path, monkeypatch):
    import errno
    import pathlib

    def denied(self, *a, **k):
        raise PermissionError(errno.EACCES, "Permission denied", str(self))

    # as root chmod does not stop us, so the refusal is injected where the runner meets it
    monkeypatch.setattr(pathlib.Path, "mkdir", denied)
    with pytest.raises(JobError, match="permission denied.*rerun"):
        run_job(job_driver.SlowStage({}), job_driver.items(3), tmp_path / "out", {"workers": 1},
                progress=False)


def _disk_full_at(monkeypatch, n: int):
    """Make the test job's n-th output write fail with ENOSPC; returns the real writer."""
    import errno

    calls = {"n": 0}
    real = job_driver.atomic_write_bytes

    def flaky(path, data, fsync=True):
        calls["n"] += 1
        if calls["n"] == n:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, data, fsync)

    monkeypatch.setattr(job_driver, "atomic_write_bytes", flaky)
    return real


def test_disk_full_is_a_clear_resumable_job_error(tmp_path, monkeypatch):

    stage = job_driver.SlowStage({})
    real = _disk_full_at(monkeypatch, 5)
    with pytest.raises(JobError, match="disk full.*rerun"):
        run_job(stage, job_driver.items(10), tmp_path, {"workers": 1}, progress=False)
    monkeypatch.setattr(job_driver, "atomic_write_bytes", real)
    s = run_job(stage, job_driver.items(10), tmp_path, {"workers": 1}, progress=False)
    assert s.skipped == 4 and s.done == 6
    assert len(list((tmp_path / "items").rglob("*.txt"))) == 10


# --------------------------------------------------------------------------- issue 16: regressions

import proctools  # noqa: E402


def _driver(out: Path, n: int, *args: str) -> list[str]:
    return [sys.executable, str(DRIVER), str(out), str(n), *args]


def _wait_for_workers(proc, n: int, timeout: float = 60) -> set[int]:
    assert proctools.wait_until(lambda: len(proctools.python_children(proc.pid)) >= n, timeout), \
        "the job's worker processes did not start"
    return proctools.python_children(proc.pid)


def test_workers_die_with_a_killed_main_process(tmp_path):
    """kill -9 of the main process left its workers blocked forever (254 MB each)."""
    out = tmp_path / "job"
    proc = subprocess.Popen(_driver(out, 2000, "--sleep", "0.02", "--workers", "3"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        workers = _wait_for_workers(proc, 2)
        assert proctools.wait_until(lambda: len(_journal_keys(out)) > 20, 60)
    finally:
        proc.kill()
        proc.wait()
    assert not proctools.wait_gone(workers, 5), "workers outlived their killed main process"


@pytest.mark.parametrize("group", [False, True], ids=["kill-main", "kill-group"])
def test_sigterm_stops_cleanly_like_ctrl_c(tmp_path, group):
    """SIGTERM (a plain `kill`; SLURM's preemption and time limit signal the whole group) stops the
    job as Ctrl-C does: exit 143, no traceback, no worker left, no item failed for it; a rerun
    finishes every item exactly once."""
    out = tmp_path / "job"
    cmd = _driver(out, 300, "--sleep", "0.02", "--workers", "3", "--shard-size", "300")
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    workers = _wait_for_workers(proc, 2)
    assert proctools.wait_until(lambda: len(_journal_keys(out)) > 20, 60)
    if group:
        os.killpg(proc.pid, signal.SIGTERM)
    else:
        os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 143, err
    assert "SIGTERM" in err and "Traceback" not in err
    assert not proctools.wait_gone(workers, 5)
    journaled = read_journal(out / "shards" / "shard-00000.journal.jsonl")
    assert journaled and all(r["status"] == "ok" for r in journaled)  # nothing blamed on the signal
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    keys = _journal_keys(out)
    assert len(keys) == 300 and len(set(keys)) == 300
    assert "failed=0" in r.stdout


def test_no_hang_when_a_replacement_worker_dies_while_starting(tmp_path):
    """The main process had set its stage up (models loaded: 64 MB here) and pickled it down the
    spawn pipe of a replacement worker; the replacement died while starting and the main process
    blocked in that write forever. Now workers load the stage pickled before any set-up, from a
    file, and the job goes on."""
    out = tmp_path / "job"
    proc = subprocess.Popen(_driver(out, 400, "--sleep", "0.01", "--workers", "2", "--setup-mb", "64",
                                    "--shard-size", "400"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = _wait_for_workers(proc, 1)
        # until the worker has done items (the main process works while it starts: killed before
        # that, it would be a worker dying as it starts, twice in a row with its replacement)
        assert proctools.wait_until(lambda: _pids_in_journal(out) & first, 60)
        for pid in first:  # a worker dies (the OOM killer, say): the pool is restarted ...
            proctools.kill(pid)
        assert proctools.wait_until(lambda: bool(proctools.python_children(proc.pid) - first), 30, 0.0005)
        for pid in proctools.python_children(proc.pid) - first:  # ... and its replacement dies as it starts
            proctools.kill(pid)
        stdout, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "done=400" in stdout and "failed=0" in stdout
    keys = _journal_keys(out)
    assert len(keys) == 400 and len(set(keys)) == 400


def test_retry_failed_redoes_the_failures_of_finished_shards(tmp_path):
    """--retry-failed did nothing once a shard had its done.json."""
    marker = tmp_path / "failing"
    marker.touch()
    stage = job_driver.SlowStage({"fail_every": 4, "fail_while": str(marker)})
    run = {"workers": 1, "shard_size": 20, "max_failure_rate": 1.0}
    s = run_job(stage, job_driver.items(40), tmp_path / "job", run, progress=False)
    assert s.failed == 10 and len(list((tmp_path / "job" / "shards").glob("*.done.json"))) == 2
    marker.unlink()  # the cause is fixed
    s = run_job(stage, job_driver.items(40), tmp_path / "job", run, progress=False)
    assert s.done == 0 and s.failed == 10  # not without asking
    s = run_job(stage, job_driver.items(40), tmp_path / "job", {**run, "retry_failed": True}, progress=False)
    assert (s.done, s.skipped, s.failed) == (10, 30, 0)
    done = [json.loads(p.read_text()) for p in sorted((tmp_path / "job" / "shards").glob("*.done.json"))]
    assert [d["failed"] for d in done] == [0, 0] and [d["done"] for d in done] == [20, 20]
    assert len(list((tmp_path / "job" / "items").rglob("*.txt"))) == 40
    assert len(s.records) == 40 and len({r["key"] for r in s.records}) == 40


def test_resume_summary_counts_failures_from_earlier_runs(tmp_path, monkeypatch):
    stage = job_driver.SlowStage({"fail_every": 4})
    run = {"workers": 1, "shard_size": 20, "max_failure_rate": 1.0}
    real = _disk_full_at(monkeypatch, 20)  # the first run stops mid-way through shard 1
    with pytest.raises(JobError, match="disk full"):
        run_job(stage, job_driver.items(40), tmp_path, run, progress=False)
    monkeypatch.setattr(job_driver, "atomic_write_bytes", real)
    s = run_job(stage, job_driver.items(40), tmp_path, run, progress=False)
    assert s.done + s.skipped == 30 and s.failed == 10 and 0 < s.failed_before < 10
    assert s.failure_counts == {"injected": 10}
    s = run_job(stage, job_driver.items(40), tmp_path, run, progress=False)  # all finished
    assert (s.done, s.skipped, s.failed, s.failed_before) == (0, 30, 10, 10)
    assert "10 failed" in s.text() and "10 of the failures from an earlier run" in s.text()


def test_resume_with_other_output_settings_is_refused(tmp_path):
    """Resumed with other settings, a job mixed 224 px JPEGs with 128 px PNGs, exit 0."""
    items = job_driver.items(40)
    run = {"workers": 1, "num_shards": 2, "shard_index": 0}
    first = job_driver.SlowStage({"render": {"size": 224, "format": "jpg"}, "run": {"workers": 1}})
    run_job(first, items, tmp_path, run, progress=False)
    other = job_driver.SlowStage({"render": {"size": 128, "format": "png"}, "run": {"workers": 2}})
    with pytest.raises(ConfigError, match=r"render\.format \"jpg\" -> \"png\".*render\.size 224 -> 128"):
        run_job(other, items, tmp_path, {**run, "shard_index": 1}, progress=False)
    assert not (tmp_path / "shards" / "shard-00001.journal.jsonl").exists()
    # other run settings (workers, shards to run) are no reason to refuse
    same = job_driver.SlowStage({"render": {"size": 224, "format": "jpg"}, "run": {"workers": 2}})
    assert run_job(same, items, tmp_path, {**run, "shard_index": 1}, progress=False).done == 20
    s = run_job(other, items, tmp_path, {**run, "overwrite": True}, progress=False)
    assert s.done == 20


def test_items_whose_outputs_would_collide_are_refused(tmp_path):
    """Keys equal once sanitised for paths (a:b and a_b) overwrote each other's outputs."""
    from facesynth.manifest import Item

    items = [Item("a:b", Path("/x/1.jpg"), "s", row=2), Item("ok", Path("/x/2.jpg"), "s", row=3),
             Item("a_b", Path("/x/3.jpg"), "s", row=4)]
    with pytest.raises(ConfigError, match=r"'a:b' \(line 2\) and 'a_b' \(line 4\)"):
        run_job(job_driver.SlowStage({}), items, tmp_path / "job", {"workers": 1}, progress=False)
    assert not (tmp_path / "job" / "items").exists()


def test_an_output_path_through_a_symlink_fails_its_item_only(tmp_path):
    """A symlink inside the output folder pointing out of it: a traceback and exit 1 before."""
    out = tmp_path / "job"
    (out / "items").mkdir(parents=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (out / "items" / "subj1").symlink_to(elsewhere)
    s = run_job(job_driver.SlowStage({}), job_driver.items(20), out, {"workers": 1}, progress=False)
    assert s.done == 16 and s.failure_counts == {"unsafe_output_path": 4}
    assert "escapes the output folder" in s.failures[0]["message"]
    assert not list(elsewhere.iterdir())


def test_temp_files_and_scratch_of_killed_runs_are_swept(tmp_path):
    from facesynth.io import HOST

    out = tmp_path / "job"
    (out / "shards").mkdir(parents=True)
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = [out / f".tmp-{HOST}-{dead.pid}-0", out / "shards" / f".tmp-{HOST}-{dead.pid}-1", out / ".tmp-x1y2z3"]
    live = out / f".tmp-{HOST}-{os.getpid()}-99"
    for p in stale + [live]:
        p.write_bytes(b"partial")
    old = time.time() - 2 * 3600
    os.utime(stale[2], (old, old))
    scratch = out / "shards" / f"proc-{HOST}-{dead.pid}"
    scratch.mkdir()
    (scratch / "lock").touch()
    (scratch / "stage.pickle").write_bytes(b"x")
    run_job(job_driver.SlowStage({}), job_driver.items(5), out, {"workers": 1}, progress=False)
    assert not [p for p in stale if p.exists()] and not scratch.exists()
    assert live.exists()  # a live process's is never touched
    assert not list((out / "shards").glob("proc-*"))  # nor is this run's own left behind


def test_peak_memory_of_main_and_workers_is_measured(tmp_path):
    s = run_job(job_driver.HeavyStage({"setup_mb": 64, "sleep": 0.01}), job_driver.items(200), tmp_path,
                {"workers": 2, "shard_size": 200}, progress=False)
    done = json.loads((tmp_path / "shards" / "shard-00000.done.json").read_text())
    assert done["peak_rss_mb"]["workers"] >= 64 and done["peak_rss_mb"]["main"] >= 64
    assert s.peak_rss_workers >= 64 << 20 and "peak memory (RSS)" in s.text()


def test_a_stuck_job_prints_its_stacks_on_sigusr2_and_goes_on(tmp_path):
    """`kill -USR2 <pid>` on a facesynth process (the CLI and every worker register it) prints
    each thread's Python stack to stderr, and the process carries on."""
    import signal
    import subprocess
    import sys

    if not hasattr(signal, "SIGUSR2"):
        pytest.skip("no SIGUSR2 on this platform")
    code = ("import os, signal, sys, time\n"
            "from facesynth.runner.worker import dump_stacks_on_signal\n"
            "dump_stacks_on_signal()\n"
            "os.kill(os.getpid(), signal.SIGUSR2)\n"
            "time.sleep(0.2)\n"
            "print('still here')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "still here" in r.stdout, r.stderr
    assert "Current thread" in r.stderr or "Thread 0x" in r.stderr, r.stderr
