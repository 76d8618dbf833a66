"""A job's totals (`JobSummary`) and its log lines (plain, or JSON for cluster logs)."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from typing import Any

MB = 1 << 20


@dataclass
class JobSummary:
    """Totals of one `run_job` call over the shards it covered.

    ``done`` items finished OK now; ``skipped`` finished OK by an earlier run; ``failed`` failed
    items, of which ``failed_before`` were recorded by an earlier run and not retried (so
    done + skipped + failed = total, shards locked by another process aside).
    """

    total: int = 0
    done: int = 0
    skipped: int = 0
    failed: int = 0
    failed_before: int = 0
    shards_run: int = 0
    shards_skipped: int = 0
    shards_locked: list = field(default_factory=list)
    failure_counts: dict = field(default_factory=dict)
    failures: list = field(default_factory=list)
    records: list = field(default_factory=list)
    seconds: float = 0.0
    peak_rss_main: int = 0  # bytes
    peak_rss_workers: int = 0  # bytes, the largest of the spawned workers (0: none)

    def add_failure(self, rec: dict, before: bool = False) -> None:
        self.failed += 1
        self.failed_before += before
        code = rec.get("code")
        self.failure_counts[code] = self.failure_counts.get(code, 0) + 1
        self.failures.append(rec)

    @property
    def failed_now(self) -> int:
        return self.failed - self.failed_before

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("total", "done", "skipped", "failed", "failed_before", "shards_run",
                                             "shards_skipped", "shards_locked", "failure_counts", "seconds",
                                             "peak_rss_main", "peak_rss_workers")}
        d["text"] = self.text()
        return d

    def text(self) -> str:
        """The closing summary printed by the CLI."""
        s = (f"{self.done} done, {self.skipped} skipped (already finished), {self.failed} failed "
             f"of {self.total} items in {self.seconds:.1f} s")
        if self.failed_before:
            s += f" ({self.failed_before} of the failures from an earlier run: --retry-failed retries them)"
        if self.shards_locked:
            s += f"; shards {self.shards_locked} were locked by another process and left to it"
        if self.failure_counts:
            top = sorted(self.failure_counts.items(), key=lambda kv: -kv[1])[:5]
            s += "\ntop failure reasons: " + ", ".join(f"{c} ({n})" for c, n in top)
        if self.peak_rss_main:
            s += f"\npeak memory (RSS): {self.peak_rss_main / MB:.0f} MB this process"
            if self.peak_rss_workers:
                s += f", {self.peak_rss_workers / MB:.0f} MB the largest worker"
        return s


class Log:
    def __init__(self, json_lines: bool, quiet: bool):
        self.json_lines = json_lines
        self.quiet = quiet

    def event(self, event: str, message: str, **fields: Any) -> None:
        if self.json_lines:
            rec = {"time": round(time.time(), 3), "event": event, "message": message, **fields}
            print(json.dumps(rec, default=str), file=sys.stderr, flush=True)
        elif event in ("warning", "error") or (event == "job_start" and not self.quiet):
            # per-shard events only in JSON logs: the progress bar already shows them
            from tqdm import tqdm

            tqdm.write(f"facesynth: {message}", file=sys.stderr)
