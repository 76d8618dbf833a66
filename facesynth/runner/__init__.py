"""The job runner every stage runs on: manifest -> shards -> workers -> per-shard writers.

Layout of a job's output folder::

    out/
      config.resolved.yaml          the effective config, once the folder accepted the run
      shards/plan.json              item count, shard count, manifest fingerprint, output settings
      shards/shard-00003.lock       flock: one process per shard at a time
      shards/shard-00003.journal.jsonl   append-only: one JSON line per finished item
      shards/shard-00003.done.json  counts, failures, seconds, peak memory, versions: finished
      shards/tmp-00003/             scratch for atomic writes; deleted when the shard starts
      shards/proc-<host>-<pid>/     one process's private files (pickled stage, lookups)
      ...                           whatever the stage's ShardWriter writes

A killed shard resumes from its journal (items journaled are not redone; the writer's
`resume` restores its state); a finished shard is skipped, or redone for its failed items with
``retry_failed``. With ``workers: N`` the items are processed by N processes, each set up once
(`Stage.setup_worker`): N - 1 spawned workers and the main process, which alone writes outputs
and the journal (so a shard's files have one writer) and works on items itself when it has
nothing to write. Workers die with the main process; SIGTERM stops a job like Ctrl-C.

Modules: `stage` (what a stage implements), `job` (run_job), `pool` (the worker pool),
`worker` (the workers' side), `files` (plan, journal, locks, checks), `summary` (totals, logs).
"""

from .files import latest_records, read_journal, shard_name
from .job import MIN_ITEMS_FOR_FAILURE_RATE, run_job
from .pool import default_workers
from .stage import RUN_SCHEMA, Result, RunSettings, ShardWriter, Stage
from .summary import JobSummary
from .worker import TIMED_OUT, WORKER_CRASHED

__all__ = ["RUN_SCHEMA", "Result", "RunSettings", "ShardWriter", "Stage", "JobSummary", "run_job", "read_journal",
           "shard_name", "latest_records", "default_workers", "WORKER_CRASHED", "TIMED_OUT", "MIN_ITEMS_FOR_FAILURE_RATE"]
