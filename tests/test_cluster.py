"""Cluster use (issue 16): concurrent array tasks on one output folder, and
scripts/slurm_render.sbatch on a real single-node SLURM cluster -- 4 tasks at once over 400 LFW
images, one cancelled mid-run, one requeued, the array resubmitted: every image ends with all
its views exactly once, identical to a plain run's."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

import proctools
import realjob
import slurm
from conftest import ROOT

SBATCH = ROOT / "scripts" / "slurm_render.sbatch"
N_IMAGES = 400


@pytest.fixture(scope="module")
def lfw400(tmp_path_factory):
    """400 LFW images, small tables, their landmarks (made in 3 shards) and a plain render of
    them: what every cluster run below must reproduce exactly."""
    d = tmp_path_factory.mktemp("lfw400")
    cache = d / "cache"
    data = {"dir": d, "cache": cache, "manifest": realjob.write_list(realjob.lfw_images(N_IMAGES), d / "images.txt"),
            "tables": realjob.bake_small(d / "tables", cache), "lm": d / "lm3", "ref": d / "ref"}
    realjob.facesynth(["landmarks", "--manifest", str(data["manifest"]), "--out", str(data["lm"]),
                       "--num-shards", "3", "--workers", "2", "--quiet"], cache)
    realjob.facesynth(["render", "--manifest", str(data["manifest"]), "--landmarks", str(data["lm"]),
                       "--tables", str(data["tables"]), "--out", str(data["ref"]), "--workers", "2", "--quiet"], cache)
    data["outputs"] = realjob.render_outputs(data["ref"])
    data["failures"] = realjob.done_failures(data["ref"])
    assert len({k for k, _ in data["outputs"]}) + len(data["failures"]) == N_IMAGES
    return data


def _same_as_reference(out: Path, ref: dict) -> None:
    """Every output of the plain run, byte for byte, each listed once; the same failures."""
    got = realjob.render_outputs(out)
    missing = sorted(set(ref["outputs"]) - set(got))
    extra = sorted(set(got) - set(ref["outputs"]))
    assert not missing and not extra, f"{len(missing)} outputs missing (e.g. {missing[:3]}), {len(extra)} extra"
    assert not [k for k in got if got[k] != ref["outputs"][k]], "outputs differ from the plain run's"
    assert realjob.done_failures(out) == ref["failures"]
    keys = realjob.journal_keys(out)
    assert len(keys) == len(set(keys)) == N_IMAGES


def test_two_array_tasks_on_one_out_lose_no_landmarks(lfw400, tmp_path):
    """Two tasks of one array (--num-shards 2 --shard-index 0/1, started 0.3 s apart) both wrote
    shards/render-landmarks.{keys,points}.npy with their own keys only; one then failed every item
    as no_landmarks. The landmarks here were made with another shard count (3) on purpose."""
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "facesynth.cli", "render", "--manifest", str(lfw400["manifest"]), "--landmarks",
           str(lfw400["lm"]), "--tables", str(lfw400["tables"]), "--out", str(out), "--workers", "2", "--quiet",
           "--num-shards", "2"]
    env = realjob.env(lfw400["cache"])
    a = subprocess.Popen(cmd + ["--shard-index", "0"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(0.3)
    b = subprocess.Popen(cmd + ["--shard-index", "1"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for p in (a, b):
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-2000:]
    _same_as_reference(out, lfw400)
    assert not list((out / "shards").glob("proc-*")) and not list((out / "shards").glob("render-landmarks*"))


def test_sbatch_script_is_valid_bash():
    r = subprocess.run(["bash", "-n", str(SBATCH)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    text = SBATCH.read_text()
    assert "--cpus-per-task=8" not in text and "#SBATCH --output=logs/" not in text


# --------------------------------------------------------------------------- a real SLURM cluster

@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    reason = slurm.skip_reason()
    if reason:
        pytest.skip(reason)
    c = slurm.Cluster(tmp_path_factory.mktemp("slurm"), cpus=4)
    try:
        c.start()
    except (RuntimeError, OSError, subprocess.SubprocessError) as e:
        c.stop()
        pytest.skip(f"could not start a test SLURM cluster here: {e}")
    yield c
    c.stop()


def _submit(cluster, submit_dir: Path, bin_dir: Path, lfw400, tasks: int, args: list[str], **env) -> str:
    """sbatch the script from `submit_dir` (not the repository) with relative paths; returns the job id."""
    environ = {**realjob.env(lfw400["cache"]), "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}",
               "TABLES": os.path.relpath(lfw400["tables"], submit_dir), **env}
    r = cluster.cmd(["sbatch", "--parsable", f"--array=0-{tasks - 1}", "-c", "1", str(SBATCH), *args],
                    cwd=submit_dir, env=environ)
    return r.stdout.strip().split(";")[0]


def _journal_lines(path: Path) -> int:
    try:
        return path.read_text().count("\n")
    except OSError:
        return 0


@pytest.mark.slurm
def test_slurm_array_cancelled_requeued_and_resubmitted_recovers_everything(cluster, lfw400, tmp_path):
    submit = tmp_path / "submit"  # any folder: no configs/ or logs/ beside it
    submit.mkdir()
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "facesynth").write_text(f"#!/bin/sh\nexec {sys.executable} -m facesynth.cli \"$@\"\n")
    (bin_dir / "facesynth").chmod(0o755)
    manifest = os.path.relpath(lfw400["manifest"], submit)
    args = [manifest, "lm", "renders"]
    job = _submit(cluster, submit, bin_dir, lfw400, 4, args)
    lm_j = submit / "lm" / "shards"
    r_j = submit / "renders" / "shards"

    # all four tasks run at once
    assert proctools.wait_until(lambda: sum(j.get("JobState") == "RUNNING" for k, j in cluster.jobs().items()
                             if k.startswith(job + "_")) == 4, 120), cluster.cmd(["squeue"]).stdout
    # task 1 cancelled while it renders, task 2 requeued while it detects landmarks
    assert proctools.wait_until(lambda: _journal_lines(lm_j / "shard-00002.journal.jsonl") >= 10, 180), cluster.logs()
    assert not (lm_j / "shard-00002.done.json").exists(), "task 2 finished its landmarks before the requeue"
    cluster.cmd(["scontrol", "requeue", f"{job}_2"])
    assert proctools.wait_until(lambda: _journal_lines(r_j / "shard-00001.journal.jsonl") >= 5, 180), cluster.logs()
    assert not (r_j / "shard-00001.done.json").exists(), "task 1 finished before it could be cancelled"
    cluster.cmd(["scancel", f"{job}_1"])
    # SLURM holds a requeued task ~2 minutes (BeginTime); start it now, beside the resubmission's task 2
    assert proctools.wait_until(lambda: cluster.jobs().get(f"{job}_2", {}).get("JobState") == "PENDING", 60)
    cluster.cmd(["scontrol", "update", f"JobId={job}_2", "StartTime=now"])
    again = _submit(cluster, submit, bin_dir, lfw400, 4, args)
    jobs = cluster.wait_all_done(600)

    states = {k: j["JobState"] for k, j in jobs.items()}
    assert states[f"{job}_1"] == "CANCELLED" and jobs[f"{job}_2"]["Restarts"] == "1", states
    assert all(states[f"{again}_{i}"] == "COMPLETED" for i in range(4)), states
    assert all(states[f"{job}_{i}"] == "COMPLETED" for i in (0, 2, 3)), states
    logs = sorted((submit / "logs").glob("facesynth-render-*.log"))
    assert len(logs) == 8, logs  # the script made its log folder
    assert "Traceback" not in "".join(p.read_text() for p in logs)
    _same_as_reference(submit / "renders", lfw400)
    lm_keys = realjob.journal_keys(submit / "lm")
    assert len(lm_keys) == len(set(lm_keys)) == N_IMAGES

    # landmarks made separately, with another shard count, are used as they are
    job3 = _submit(cluster, submit, bin_dir, lfw400, 2, [manifest, os.path.relpath(lfw400["lm"], submit), "renders2"],
                   WRITER="files")
    jobs = cluster.wait_all_done(300)
    assert all(jobs[f"{job3}_{i}"]["JobState"] == "COMPLETED" for i in range(2))
    assert "as it is" in next((submit / "logs").glob(f"facesynth-render-{job3}_0.log")).read_text()
    _same_as_reference(submit / "renders2", lfw400)

