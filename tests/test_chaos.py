"""Chaos (issue 16): 30 random SIGKILLs of real landmarks and render jobs on LFW images -- of
the main process (then the job is rerun to resume), of a single worker, and of a worker while
it starts. Every job must end with 0 lost, 0 duplicated and 0 corrupt outputs (each equal to a
clean run's, byte for byte), no worker left behind, and no run longer than twice the clean run
(plus a few seconds: the machine is shared and noisy; the clean run is timed in this test)."""

from __future__ import annotations

import random
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import proctools
import realjob

N_IMAGES = 40
ROUNDS = {"main": 5, "worker": 5, "starting_worker": 5}  # per stage: 2 x 15 = 30 kills
SLACK_SECONDS = 5.0
SEED = 16


class Job:
    """One stage's command over the chaos images, and how to check a finished output."""

    def __init__(self, stage: str, data: dict):
        self.stage = stage
        self.data = data
        self.cache = data["cache"]

    def argv(self, out: Path) -> list[str]:
        base = [sys.executable, "-m", "facesynth.cli", self.stage, "--manifest", str(self.data["manifest"]),
                "--out", str(out), "--workers", "2", "--shard-size", "15", "--quiet"]
        if self.stage == "render":
            base += ["--landmarks", str(self.data["lm_ref"]), "--tables", str(self.data["tables"])]
        return base

    def start(self, out: Path) -> subprocess.Popen:
        return subprocess.Popen(self.argv(out), env=realjob.env(self.cache), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)

    def check(self, out: Path) -> None:
        keys = realjob.journal_keys(out)
        assert len(keys) == len(set(keys)) == N_IMAGES, "items lost or journaled twice"
        assert realjob.done_failures(out) == self.data[f"{self.stage}_failures"]
        if self.stage == "landmarks":
            got, ref = realjob.landmark_points(out), self.data["lm_points"]
            assert got.keys() == ref.keys() and all(np.array_equal(got[k], ref[k]) for k in ref)
        else:
            got, ref = realjob.render_outputs(out), self.data["render_outputs"]
            assert got.keys() == ref.keys(), "outputs lost or extra"
            assert all(got[k] == ref[k] for k in ref), "outputs differ from the clean run's"
        leftovers = [p for p in out.rglob("*") if p.name.startswith((".tmp-", "proc-", "tmp-"))
                     or p.suffix == ".partial"]
        assert not leftovers, leftovers


def _timed(job: Job, out: Path) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.time()
    p = job.start(out)
    stdout, stderr = p.communicate(timeout=600)
    return time.time() - t0, subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr)


@pytest.fixture(scope="module")
def chaos_data(tmp_path_factory):
    d = tmp_path_factory.mktemp("chaos")
    cache = d / "cache"
    data = {"dir": d, "cache": cache, "manifest": realjob.write_list(realjob.lfw_images(N_IMAGES), d / "images.txt"),
            "tables": realjob.bake_small(d / "tables", cache), "lm_ref": d / "lm_ref", "clean": {}}
    for stage in ("landmarks", "render"):
        job = Job(stage, data)
        seconds, r = _timed(job, data["lm_ref"] if stage == "landmarks" else d / "render_ref")
        assert r.returncode == 0, r.stderr[-2000:]
        data["clean"][stage] = [seconds]
    data["lm_points"] = realjob.landmark_points(data["lm_ref"])
    data["landmarks_failures"] = realjob.done_failures(data["lm_ref"])
    data["render_outputs"] = realjob.render_outputs(d / "render_ref")
    data["render_failures"] = realjob.done_failures(d / "render_ref")
    return data


def _stacks(p: subprocess.Popen) -> str:
    """The Python stacks of a hung job and its workers (`kill -USR2`, the CLI's faulthandler),
    then the job killed: the tail of its stderr."""
    from facesynth.runner.worker import STACK_SIGNAL

    workers = proctools.python_children(p.pid)
    for pid in [p.pid, *workers]:
        proctools.kill(pid, STACK_SIGNAL)
    time.sleep(2.0)
    for pid in [p.pid, *workers]:
        proctools.kill(pid)
    _, err = p.communicate()
    return (err or "")[-6000:]


def _kill_round(job: Job, out: Path, kind: str, rng: random.Random, limit: float) -> str | None:
    """One round: start, SIGKILL what `kind` says at a random moment, finish and check.
    Returns what happened, or None when the kill came too late (the job had ended): redo."""
    clean = max(job.data["clean"][job.stage])
    t0 = time.time()
    p = job.start(out)
    try:
        if kind == "starting_worker":  # inside its start-up: imports, models or tables
            assert proctools.wait_until(lambda: bool(proctools.python_children(p.pid)), 60, 0.001)
            time.sleep(rng.uniform(0.0, 0.5))
            victims = proctools.python_children(p.pid)
        elif kind == "worker":  # a worker at work
            assert proctools.wait_until(lambda: bool(proctools.python_children(p.pid)) and
                                        len(realjob.journal_keys(out)) > 0, 60, 0.005)
            time.sleep(rng.uniform(0.0, 0.6) * max(0.0, clean - (time.time() - t0)))
            victims = set(sorted(proctools.python_children(p.pid))[:1])
        else:
            time.sleep(rng.uniform(0.05, 0.85) * clean)
            victims = {p.pid} if p.poll() is None else set()
        workers = proctools.python_children(p.pid)
        killed = [v for v in victims if proctools.kill(v)]
        at = time.time() - t0
        try:
            stdout, stderr = p.communicate(timeout=max(limit * 3, 120))
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{kind} killed at {at:.2f} s: the job hung; its stacks:\n{_stacks(p)}") from None
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    first = time.time() - t0
    if not killed:
        return None
    note = f"{kind} killed at {at:.2f} s"
    if kind == "main":
        assert not proctools.wait_gone(workers, 5), "workers outlived their killed main process"
        seconds, r = _timed(job, out)  # resume
        assert r.returncode == 0, r.stderr[-2000:]
        assert seconds <= limit, f"the resumed run took {seconds:.1f} s (limit {limit:.1f} s)"
        note += f", resumed in {seconds:.1f} s"
    else:
        assert p.returncode == 0, stderr[-2000:]
        assert first <= limit, f"the run took {first:.1f} s with its worker killed (limit {limit:.1f} s)"
        assert "worker_crashed" not in stdout, "an item was blamed for an outside kill"
        note += f", run took {first:.1f} s"
    job.check(out)
    return note


@pytest.mark.chaos
@pytest.mark.parametrize("stage", ["landmarks", "render"])
def test_random_sigkills_lose_duplicate_and_corrupt_nothing(chaos_data, tmp_path, stage):
    job = Job(stage, chaos_data)
    rng = random.Random(f"{SEED}-{stage}")
    kinds = [k for k, n in ROUNDS.items() for _ in range(n)]
    rng.shuffle(kinds)
    log = []
    for i, kind in enumerate(kinds):
        limit = 2 * max(chaos_data["clean"][stage]) + SLACK_SECONDS
        note = None
        for attempt in range(4):  # a kill that came after the job's end is redone
            try:
                note = _kill_round(job, tmp_path / f"r{i}-{attempt}", kind, rng, limit)
            except AssertionError as e:
                raise AssertionError(f"round {i} ({kind}) of {stage}: {e}\nclean runs "
                                     f"{chaos_data['clean'][stage]}\n" + "\n".join(log)) from None
            if note:
                break
        assert note, f"round {i} ({kind}): the job ended before every kill"
        log.append(f"round {i}: {note}")
        if i % 5 == 4:  # re-time the clean run now and then: the machine's speed drifts
            seconds, r = _timed(job, tmp_path / f"clean{i}")
            assert r.returncode == 0
            chaos_data["clean"][stage].append(seconds)
            job.check(tmp_path / f"clean{i}")
    print(f"{stage}: clean runs {[round(s, 1) for s in chaos_data['clean'][stage]]} s\n" + "\n".join(log))
