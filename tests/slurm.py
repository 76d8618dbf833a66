"""A private single-node SLURM cluster for tests: Debian's slurmctld, slurmd and munge started
by the test in a folder of its own (own munge key and socket, own ports, state, logs), stopped
after. Nothing system-wide is touched, so it runs beside any other SLURM or munge.

Works as root on Linux with the packages installed (``.ci/run`` installs slurmctld, slurmd,
slurm-client and munge when it runs as root with apt); `skip_reason` says why not otherwise.
``ProctrackType=proctrack/linuxproc`` and ``TaskPlugin=task/none`` need no cgroups;
``SlurmdParameters=config_overrides`` lets the node declare more CPUs than the machine has.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

BINARIES = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "scontrol", "scancel", "srun")
SBIN = ("/usr/sbin", "/usr/bin", "/sbin", "/bin")


def _which(name: str) -> str | None:
    return shutil.which(name) or next((f"{d}/{name}" for d in SBIN if os.access(f"{d}/{name}", os.X_OK)), None)


def skip_reason() -> str | None:
    """Why a cluster cannot be started here, or None."""
    if not sys.platform.startswith("linux"):
        return "a test SLURM cluster needs Linux"
    if os.geteuid() != 0:
        return "a test SLURM cluster needs root (slurmd runs jobs as their user)"
    missing = [b for b in BINARIES if _which(b) is None]
    if missing:
        return (f"SLURM is not installed ({', '.join(missing)} missing): `apt-get install slurmctld slurmd "
                "slurm-client munge` (.ci/run does it when it runs as root with apt)")
    return None


def _free_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


class Cluster:
    """One node (this host, `cpus` CPUs declared), one partition; `start` then `stop`."""

    def __init__(self, folder: Path, cpus: int = 4, memory_mb: int = 8000):
        self.dir = Path(folder)
        self.cpus = cpus
        self.memory_mb = memory_mb
        self.host = socket.gethostname().split(".")[0]
        self.conf = self.dir / "slurm.conf"
        self.env = {**os.environ, "SLURM_CONF": str(self.conf)}
        for var in [v for v in self.env if v.startswith("SLURM_") and v != "SLURM_CONF"]:
            del self.env[var]  # not those of a job this test might itself run in
        self._pidfiles = []

    def _write_config(self) -> None:
        d = self.dir
        for sub in ("munge-key", "munge", "state", "spool", "log"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        os.chmod(d / "munge-key", 0o700)
        key = d / "munge-key" / "munge.key"
        key.write_bytes(os.urandom(1024))
        os.chmod(key, 0o400)
        ctld_port, d_port = _free_ports(2)
        self.conf.write_text("\n".join([
            "ClusterName=facesynthtest", f"SlurmctldHost={self.host}", "SlurmUser=root", "SlurmdUser=root",
            f"SlurmctldPort={ctld_port}", f"SlurmdPort={d_port}", "AuthType=auth/munge", "CredType=cred/munge",
            f"AuthInfo=socket={d / 'munge' / 'munge.sock'}", f"StateSaveLocation={d / 'state'}",
            f"SlurmdSpoolDir={d / 'spool'}", f"SlurmctldPidFile={d / 'slurmctld.pid'}",
            f"SlurmdPidFile={d / 'slurmd.pid'}", f"SlurmctldLogFile={d / 'log' / 'slurmctld.log'}",
            f"SlurmdLogFile={d / 'log' / 'slurmd.log'}", "ProctrackType=proctrack/linuxproc",
            "TaskPlugin=task/none", "JobAcctGatherType=jobacct_gather/none",
            "AccountingStorageType=accounting_storage/none", "MpiDefault=none", "SchedulerType=sched/backfill",
            "SelectType=select/cons_tres", "SelectTypeParameters=CR_Core_Memory", "SlurmdParameters=config_overrides",
            "ReturnToService=2", "MinJobAge=3600", "KillWait=30",
            f"NodeName={self.host} CPUs={self.cpus} RealMemory={self.memory_mb} State=UNKNOWN",
            "PartitionName=test Nodes=ALL Default=YES MaxTime=INFINITE State=UP", ""]))

    def start(self, timeout: float = 60) -> None:
        """Start munged, slurmctld and slurmd; RuntimeError (with their logs) if `srun` fails."""
        self._write_config()
        d = self.dir
        self._pidfiles = [d / "slurmd.pid", d / "slurmctld.pid", d / "munge" / "munged.pid"]
        self._run([_which("munged"), "--force", f"--key-file={d / 'munge-key' / 'munge.key'}",
                   f"--socket={d / 'munge' / 'munge.sock'}", f"--pid-file={d / 'munge' / 'munged.pid'}",
                   f"--log-file={d / 'log' / 'munged.log'}", f"--seed-file={d / 'munge-key' / 'seed'}"])
        self._run([_which("slurmctld"), "-f", str(self.conf)])
        self._run([_which("slurmd"), "-f", str(self.conf)])
        end = time.time() + timeout
        while time.time() < end:
            r = self.cmd(["srun", "-N1", "-n1", "true"], check=False, timeout=30)
            if r.returncode == 0:
                return
            time.sleep(1)
        raise RuntimeError(f"the test SLURM cluster did not run a job in {timeout:.0f} s:\n{self.logs()}")

    def _run(self, argv: list[str]) -> None:
        r = subprocess.run(argv, capture_output=True, text=True, timeout=60, env=self.env)
        if r.returncode != 0:
            raise RuntimeError(f"{Path(argv[0]).name} failed ({r.returncode}): {r.stderr.strip()}\n{self.logs()}")

    def cmd(self, argv: list[str], check: bool = True, timeout: float = 60, **kw) -> subprocess.CompletedProcess:
        """A SLURM client command (sbatch, squeue, ...) against this cluster."""
        env = {**self.env, **kw.pop("env", {})}
        r = subprocess.run([_which(argv[0]) or argv[0], *argv[1:]], capture_output=True, text=True,
                           timeout=timeout, env=env, **kw)
        if check and r.returncode != 0:
            raise RuntimeError(f"{' '.join(argv)} failed ({r.returncode}): {r.stderr.strip()}")
        return r

    def jobs(self) -> dict[str, dict]:
        """Job id (``123_4`` for array tasks) -> fields of `scontrol show job` (finished ones too)."""
        out = self.cmd(["scontrol", "show", "job", "--oneliner"], check=False).stdout
        jobs = {}
        for line in out.splitlines():
            fields = dict(kv.split("=", 1) for kv in line.split() if "=" in kv)
            if "JobId" not in fields:
                continue
            jid = fields["JobId"]
            if fields.get("ArrayJobId") and fields.get("ArrayTaskId", "").isdigit():
                jid = f"{fields['ArrayJobId']}_{fields['ArrayTaskId']}"
            jobs[jid] = fields
        return jobs

    def wait_all_done(self, timeout: float) -> dict[str, dict]:
        """Wait until no job is pending or running; returns `jobs()`."""
        end = time.time() + timeout
        while time.time() < end:
            jobs = self.jobs()
            if jobs and not any(j.get("JobState") in ("PENDING", "RUNNING", "CONFIGURING", "COMPLETING",
                                                      "REQUEUED", "SUSPENDED") for j in jobs.values()):
                return jobs
            time.sleep(0.5)
        raise TimeoutError(f"jobs still queued after {timeout:.0f} s: {self.cmd(['squeue'], check=False).stdout}")

    def logs(self, lines: int = 25) -> str:
        out = []
        for p in sorted((self.dir / "log").glob("*.log")):
            tail = p.read_text(errors="replace").splitlines()[-lines:]
            out.append(f"--- {p.name}\n" + "\n".join(tail))
        return "\n".join(out)

    def stop(self) -> None:
        """Cancel every job and stop the daemons (by their pid files)."""
        try:
            self.cmd(["scancel", "--full", "--user=root"], check=False, timeout=20)
        except (OSError, subprocess.SubprocessError):
            pass
        for pidfile in self._pidfiles:
            try:
                pid = int(pidfile.read_text().split()[0])
                os.kill(pid, signal.SIGTERM)
            except (OSError, ValueError, IndexError):
                continue
            end = time.time() + 15
            while time.time() < end and _alive(pid):
                time.sleep(0.1)
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie whose parent has not reaped it yet has stopped
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False
