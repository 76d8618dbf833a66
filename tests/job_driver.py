"""A tiny real job for runner tests: writes one file per item, optionally slowly or failing.

Run as a script (spawn workers re-import it): python job_driver.py OUT N [--sleep S] [--workers K]
[--shard-size M] [--fail-every F] [--crash I ...] [--setup-mb MB] [--retry-failed] [--num-shards N
--shard-index I]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from facesynth.errors import ItemError, JobError, JobInterrupted  # noqa: E402
from facesynth.io import atomic_write_bytes  # noqa: E402
from facesynth.manifest import Item  # noqa: E402
from facesynth.paths import safe_join, safe_relpath  # noqa: E402
from facesynth.runner import Result, ShardWriter, Stage, run_job  # noqa: E402


class FileWriter(ShardWriter):
    def __init__(self, out: Path):
        self.out = out

    def write(self, item, result):
        p = safe_join(self.out, "items", item.key + ".txt")
        atomic_write_bytes(p, result.blobs["text"], fsync=False)
        return {"file": str(p.relative_to(self.out))}


class SlowStage(Stage):
    name = "slow"

    def process(self, item):
        time.sleep(self.config.get("sleep", 0.0))
        n = int(item.key.rsplit("_", 1)[-1])
        every = self.config.get("fail_every", 0)
        if self.config.get("fail_while") and not os.path.exists(self.config["fail_while"]):
            every = 0  # failures injected only while that file exists (the config stays the same)
        if every and n % every == 0:
            raise ItemError("injected", f"{item.key}: failure injected for the test")
        if n in self.config.get("crash", ()):
            os._exit(3)  # a worker dying in native code: no exception, no result
        if n in self.config.get("hang", ()):
            time.sleep(3600)  # a worker spinning on a pathological file
        return Result({"n": n, "pid": os.getpid()}, {"text": (f"item {n}\n" * 50).encode()})

    def make_writer(self, out_dir, shard):
        return FileWriter(out_dir)

    def output_key(self, item):
        return safe_relpath(item.key)  # FileWriter's items/<key>.txt


class HeavyStage(SlowStage):
    """Loads `setup_mb` MB in `setup_worker` (as a stage loading its models would), in the main
    process too; crashes its worker on the items in config["crash"] (not in the main process)."""

    def setup_worker(self):
        self.models = b"m" * (int(self.config.get("setup_mb", 0)) << 20)

    def process(self, item):
        n = int(item.key.rsplit("_", 1)[-1])
        if n in self.config.get("crash", ()) and multiprocessing.parent_process() is None:
            time.sleep(self.config.get("sleep", 0.0))  # the main process does not crash: a worker must
            return Result({"n": n, "pid": os.getpid()}, {"text": (f"item {n}\n" * 50).encode()})
        return super().process(item)


class CrashingStage(SlowStage):
    """Kills its worker process on the items in config["crash"]; runs only in workers."""

    main_process_works = False

    def setup_worker(self):
        if self.config.get("fail_setup"):
            raise RuntimeError("cannot load the models (injected)")


class HalfResultStage(CrashingStage):
    """Its worker dies part-way through sending back the result of an item in config["half"]
    (the OOM killer or a `kill -9` landing mid-write), once: the parent holds half a message in
    the pool's shared result pipe (and the pipe's write lock stays taken). `config["once"]`: a file
    that marks the death as done, so the item's retry succeeds."""

    MARK = b"facesynth-test-half-result"

    def setup_worker(self):
        import multiprocessing.connection as C
        import signal
        import struct

        send_bytes, once = C.Connection._send_bytes, self.config["once"]

        def half_then_die(conn, buf):
            if self.MARK in bytes(buf) and not os.path.exists(once):
                Path(once).touch()
                conn._send(struct.pack("!i", len(buf)) + bytes(buf[:len(buf) // 2]))
                os.kill(os.getpid(), signal.SIGKILL)
            send_bytes(conn, buf)

        C.Connection._send_bytes = half_then_die

    def process(self, item):
        r = super().process(item)
        if r.record["n"] in self.config.get("half", ()):
            r.blobs["text"] += self.MARK
        return r


class StillbornStage(SlowStage):
    """Its worker processes die as they start (as with a script that starts a job without an
    ``if __name__ == "__main__":`` guard): unpickling it in another process exits."""

    def __init__(self, config):
        super().__init__(config)
        self.origin = os.getpid()

    def __setstate__(self, state):
        if os.getpid() != state["origin"]:
            os._exit(1)
        self.__dict__.update(state)


def items(n: int) -> list[Item]:
    return [Item(key=f"subj{i % 5}/item_{i}", path=Path(f"/nonexistent/{i}.jpg"), subject=f"subj{i % 5}")
            for i in range(n)]


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("n", type=int)
    ap.add_argument("--sleep", type=float, default=0.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--shard-size", type=int, default=50)
    ap.add_argument("--fail-every", type=int, default=0)
    ap.add_argument("--crash", type=int, nargs="*", default=[])
    ap.add_argument("--hang", type=int, nargs="*", default=[], help="items that sleep an hour (only while the "
                    "file --hang-while exists, when given)")
    ap.add_argument("--hang-while", default=None)
    ap.add_argument("--item-timeout", type=float, default=0.0)
    ap.add_argument("--setup-mb", type=int, default=0)
    ap.add_argument("--retry-failed", action="store_true")
    ap.add_argument("--num-shards", type=int, default=None)
    ap.add_argument("--shard-index", type=int, default=None)
    a = ap.parse_args()
    hang = a.hang if a.hang_while is None or os.path.exists(a.hang_while) else []
    config = {"sleep": a.sleep, "fail_every": a.fail_every, "crash": a.crash, "setup_mb": a.setup_mb, "hang": hang}
    try:
        s = run_job(HeavyStage(config), items(a.n), Path(a.out),
                    {"workers": a.workers, "shard_size": a.shard_size, "quiet": True, "max_failure_rate": 1.0,
                     "retry_failed": a.retry_failed, "num_shards": a.num_shards, "shard_index": a.shard_index,
                     "item_timeout": a.item_timeout},
                    progress=False)
    except JobInterrupted as e:  # as the CLI does
        print(f"error: {e}", file=sys.stderr)
        sys.exit(128 + e.signum)
    except JobError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(3)
    print(f"done={s.done} skipped={s.skipped} failed={s.failed} failed_before={s.failed_before} "
          f"locked={s.shards_locked}", flush=True)
