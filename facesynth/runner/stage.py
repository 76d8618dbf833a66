"""What a stage gives the runner: per-item work (`Stage`), its results (`Result`) and the
per-shard writer that persists them (`ShardWriter`); and the ``run`` settings of every job."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from ..config import Field, settings_class
from ..manifest import Item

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
        "wait_locked": Field(False, bool, "wait for a shard another process is working on, instead of leaving it "
                             "to that process (then skip it once finished)"),
        "overwrite": Field(False, bool, "redo finished shards and items instead of resuming (also: resume "
                           "with other output settings)"),
        "retry_failed": Field(False, bool, "retry items that failed before, finished shards included"),
        "max_failure_rate": Field(0.5, float, "fail the job when more than this fraction of the items tried "
                                  "fails (checked after 20 items; a smaller job fails when all of them do); 1.0 disables",
                                  check=lambda v: None if 0.0 <= v <= 1.0 else "must be in [0, 1]"),
        "item_timeout": Field(1800.0, float, "seconds without any result from the worker processes after which "
                              "they are stopped and their items retried one at a time; an item that stalls a worker "
                              "alone twice fails as timed_out (a hang in native code on a pathological file); an "
                              "item the main process has worked on this long is journaled as timed_out and the run "
                              "ends (exit 3) to resume without it. 0: wait for ever",
                              check=lambda v: None if v >= 0 else "must be >= 0"),
        "quiet": Field(False, bool, "no progress bar"),
        "log_json": Field(False, bool, "structured JSON log lines on stderr (for cluster logs)"),
    }
}
RunSettings = settings_class("run", RUN_SCHEMA["run"])

# config values that never change an item's outputs (`Stage.output_settings` leaves them out)
NEUTRAL_SETTINGS = ("io.out", "io.manifest")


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
        """Persist `result.blobs`; return extra fields to store in the item's journal record.
        Raise ItemError for an item whose outputs cannot be written (e.g. ``unsafe_output_path``)."""
        return {}

    def close(self, records: list[dict]) -> None:
        """All OK records of the shard, manifest order: write per-shard files atomically."""


class Stage:
    """One kind of per-item work.

    The runner pickles a stage to its worker processes once, before `setup_worker` runs
    anywhere, so keep the state plain (config, small lookups, file paths) and load heavy things
    (models, tables) in `setup_worker`, once per process.
    """

    name = "stage"
    #: False for per-item code that may take the interpreter down with it (an untrusted native
    #: decoder, say): the main process then only writes, and only workers, replaceable, process.
    main_process_works = True
    #: config values (``section.key``) besides NEUTRAL_SETTINGS that do not change outputs
    resume_neutral: tuple[str, ...] = ()

    def __init__(self, config: dict):
        self.config = config

    def prepare(self, items: list[Item], scratch: Path) -> None:
        """Main process, before any work: build what the workers share (e.g. a lookup in files
        under `scratch`, a folder private to this process and removed when the job ends).
        `items`: those of the shards this process is going to work on."""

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

    def output_key(self, item: Item) -> str | None:
        """Where the item's own output files go (two items with the same key would overwrite
        each other's: the runner refuses such a manifest), e.g. ``paths.safe_relpath(item.key)``;
        None (the default) for a stage that writes per-shard files only."""
        return None

    def output_settings(self) -> dict:
        """``{"section.key": value}`` of every config value that changes what the outputs are: a
        resume with other values is refused (it would mix outputs). Default: the whole config but
        the ``run`` section, NEUTRAL_SETTINGS and `resume_neutral`; ``io`` values naming an
        existing file or folder are compared by their resolved path."""
        neutral = set(NEUTRAL_SETTINGS) | set(self.resume_neutral)
        out = {}
        for section, body in self.config.items():
            if section == "run":
                continue
            if not isinstance(body, dict):
                out[section] = _plain(body)
                continue
            for key, value in body.items():
                name = f"{section}.{key}"
                if name in neutral:
                    continue
                if section == "io" and isinstance(value, str) and value and os.path.exists(value):
                    value = os.path.realpath(value)
                out[name] = _plain(value)
        return out


def _plain(value):
    """`value` as JSON would give it back (tuples as lists, ...), for comparisons."""
    return json.loads(json.dumps(value, default=str))
