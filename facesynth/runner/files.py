"""A job folder's own files: the plan (what the folder holds), per-shard lock, journal and
done file, a process's scratch folder, and the checks made before any work starts."""

from __future__ import annotations

import fcntl
import json
import os
import platform
import shutil
import time
from pathlib import Path
from typing import Iterable

from .. import io as fio
from ..digest import keys_sha256
from ..errors import ConfigError, excerpt
from ..manifest import Item
from .stage import Stage


def shard_name(shard: int) -> str:
    return f"shard-{shard:05d}"


def _flock(path: Path, wait: bool = False) -> int | None:
    """An fd holding an exclusive flock on `path` (created), or None when another process holds
    it (with `wait`: once it has released it)."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
    except BaseException as e:
        os.close(fd)
        if isinstance(e, OSError):
            return None
        raise
    return fd


class ShardFiles:
    def __init__(self, out_dir: Path, shard: int):
        self.dir = out_dir / "shards"
        self.shard = shard
        name = shard_name(shard)
        self.lock_path = self.dir / f"{name}.lock"
        self.journal = self.dir / f"{name}.journal.jsonl"
        self.done = self.dir / f"{name}.done.json"
        self.tmp = self.dir / f"tmp-{shard:05d}"
        self._lock_fd: int | None = None

    def try_lock(self, wait: bool = False) -> bool:
        """Take the shard's lock; False if another process holds it (with `wait`: block until
        it is released -- a signal still interrupts the wait)."""
        fd = _flock(self.lock_path, wait)
        if fd is None:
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

    def read_done(self) -> dict | None:
        """The shard's done.json, or None (missing or unreadable: the shard is not finished)."""
        try:
            return json.loads(self.done.read_text())
        except (OSError, ValueError):
            return None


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


def latest_records(journal: Iterable[dict]) -> dict[str, dict]:
    """key -> its last journal record (a retried item's newer record wins)."""
    out: dict[str, dict] = {}
    for r in journal:
        if "key" in r:
            out[r["key"]] = r
    return out


# --------------------------------------------------------------------------- the plan

def _settings_diff(have: dict, want: dict) -> list[str]:
    keys = sorted(set(have) | set(want))
    return [f"{k} {json.dumps(have.get(k))} -> {json.dumps(want.get(k))}" for k in keys if have.get(k) != want.get(k)]


def check_plan(shard_dir: Path, stage: Stage, items: list[Item], num_shards: int, overwrite: bool) -> None:
    """Accept the job folder or refuse it before any work: a folder made from another manifest,
    shard count or output settings would end up mixing outputs. The first job into a folder
    records its plan (created atomically: concurrent array tasks agree on one)."""
    want = {"items": len(items), "num_shards": num_shards, "keys_sha256": keys_sha256(it.key for it in items)[:16]}
    settings = stage.output_settings()
    record = {**want, "stage": stage.name, "settings": settings}
    p = shard_dir / "plan.json"
    text = json.dumps(record, indent=1, sort_keys=True, default=str) + "\n"
    if overwrite:
        fio.atomic_write_text(p, text)
        return
    if fio.atomic_create_text(p, text):
        return
    try:
        have = json.loads(p.read_text())
    except (OSError, ValueError):
        have = None
    if have is None or not _has_outputs(shard_dir):
        # nothing made yet (a first try refused later, say): nothing to mix, the new plan holds
        if have != record:
            fio.atomic_write_text(p, text)
        return
    if {k: have.get(k) for k in want} != want:
        raise ConfigError(
            f"{shard_dir.parent} holds a run over a different manifest or shard count "
            f"(had {have.get('items')} items in {have.get('num_shards')} shards, now {len(items)} in "
            f"{num_shards}); resume needs the same manifest and shards: use --overwrite or a new --out")
    if "settings" in have and have["settings"] != settings:
        diff = _settings_diff(have["settings"], settings)
        shown = "; ".join(diff[:8]) + (f"; ... ({len(diff)} in all)" if len(diff) > 8 else "")
        raise ConfigError(
            f"{shard_dir.parent} holds outputs made with other settings ({shown}): resuming would mix "
            "outputs of both. Rerun with the settings it was made with (its config.resolved.yaml), use "
            "--overwrite to redo everything with the new ones, or a new --out")


def _has_outputs(shard_dir: Path) -> bool:
    """Whether any shard of the folder finished an item (a done file or a journal line)."""
    if any(shard_dir.glob("shard-*.done.json")):
        return True
    return any(j.stat().st_size > 0 for j in shard_dir.glob("shard-*.journal.jsonl"))


def check_output_keys(stage: Stage, items: list[Item], out: Path) -> None:
    """Refuse a manifest whose items would write the same outputs (keys that differ only in
    characters the output names cannot hold, or only in case on a case-insensitive filesystem)."""
    fold = _case_insensitive(out / "shards")
    seen: dict[str, Item] = {}
    clashes = []
    for it in items:
        k = stage.output_key(it)
        if k is None:
            continue
        k = k.casefold() if fold else k
        first = seen.setdefault(k, it)
        if first is not it:
            clashes.append((first, it, k))
    if clashes:
        def where(it: Item) -> str:
            return f"{excerpt(it.key, 60)}" + (f" (line {it.row})" if it.row is not None else "")

        shown = "; ".join(f"{where(a)} and {where(b)} -> {excerpt(k, 60)}" for a, b, k in clashes[:8])
        more = f"; ... ({len(clashes)} clashes in all)" if len(clashes) > 8 else ""
        raise ConfigError(f"manifest items would overwrite each other's outputs: {shown}{more}. Give them "
                          "distinct keys (a 'key' column)" + (" (this filesystem ignores case)" if fold else ""))


def _case_insensitive(folder: Path) -> bool:
    probe = folder / f".case-probe-{os.getpid()}"
    try:
        probe.touch()
        try:
            return (folder / probe.name.upper()).exists()
        finally:
            probe.unlink(missing_ok=True)
    except OSError:
        return False


# --------------------------------------------------------------------------- scratch

class ProcessScratch:
    """``shards/proc-<host>-<pid>/``: files private to this process (the pickled stage, a
    stage's lookups), removed when the job ends. An flock held for the job's life tells a
    later run that a folder left by a killed process is stale (`sweep_stale`)."""

    PREFIX = "proc-"

    def __init__(self, shard_dir: Path):
        self.dir = shard_dir / f"{self.PREFIX}{fio.HOST}-{os.getpid()}"
        shutil.rmtree(self.dir, ignore_errors=True)  # a dead process's with our pid
        self.dir.mkdir(parents=True)
        self._fd = _flock(self.dir / "lock")

    def remove(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    @classmethod
    def sweep_stale(cls, shard_dir: Path, min_age: float = 60.0) -> int:
        """Remove the scratch folders of dead processes; returns how many."""
        n = 0
        for d in shard_dir.glob(cls.PREFIX + "*"):
            try:
                if not d.is_dir() or time.time() - d.stat().st_mtime < min_age and not (d / "lock").exists():
                    continue  # being created
                fd = _flock(d / "lock")
            except OSError:
                continue
            if fd is None:
                continue  # its process lives
            try:
                shutil.rmtree(d, ignore_errors=True)
                n += 1
            finally:
                os.close(fd)
        return n


def sweep(out: Path) -> None:
    """Temp files and scratch folders of killed runs at the top of a job folder."""
    fio.sweep_temp_files(out)
    fio.sweep_temp_files(out / "shards")
    ProcessScratch.sweep_stale(out / "shards")

