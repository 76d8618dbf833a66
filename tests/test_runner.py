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
from facesynth.runner import read_journal, run_job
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

    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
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
    cmd = [sys.executable, str(DRIVER), str(out), "200", "--sleep", "0.02", "--workers", "2",
           "--shard-size", "200"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and len(_journal_keys(out) if (out / "shards").exists() else []) < 20:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal sends
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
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


def test_disk_full_is_a_clear_resumable_job_error(tmp_path, monkeypatch):
    import errno

    stage = job_driver.SlowStage({})
    calls = {"n": 0}
    real = job_driver.atomic_write_bytes

    def flaky(path, data, fsync=True):
        calls["n"] += 1
        if calls["n"] == 5:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, data, fsync)

    monkeypatch.setattr(job_driver, "atomic_write_bytes", flaky)
    with pytest.raises(JobError, match="disk full.*rerun"):
        run_job(stage, job_driver.items(10), tmp_path, {"workers": 1}, progress=False)
    monkeypatch.setattr(job_driver, "atomic_write_bytes", real)
    s = run_job(stage, job_driver.items(10), tmp_path, {"workers": 1}, progress=False)
    assert s.skipped == 4 and s.done == 6
    assert len(list((tmp_path / "items").rglob("*.txt"))) == 10
