"""Deterministic shard plans: the same manifest always splits the same way, on any machine.

Shard i of N holds the contiguous block ``items[i*n//N : (i+1)*n//N]`` of the manifest order.
"""

from __future__ import annotations

import math
import os
from typing import Mapping

from .errors import ConfigError

DEFAULT_SHARD_SIZE = 1000


def shard_bounds(n_items: int, num_shards: int) -> list[tuple[int, int]]:
    """(start, end) of every shard; together they partition range(n_items) exactly."""
    if num_shards < 1:
        raise ConfigError(f"run.num_shards must be >= 1, got {num_shards}")
    return [(i * n_items // num_shards, (i + 1) * n_items // num_shards) for i in range(num_shards)]


def slurm_shard(env: Mapping[str, str] | None = None) -> tuple[int | None, int | None]:
    """(num_shards, shard_index) from a SLURM array job's variables, or (None, None).

    Uses SLURM_ARRAY_TASK_COUNT (or MAX-MIN+1) and SLURM_ARRAY_TASK_ID - SLURM_ARRAY_TASK_MIN, so
    ``--array=1-10`` and ``--array=0-9`` both give shards 0..9.
    """
    env = os.environ if env is None else env
    tid = env.get("SLURM_ARRAY_TASK_ID")
    if tid in (None, ""):
        return None, None
    try:
        task = int(tid)
        lo = int(env.get("SLURM_ARRAY_TASK_MIN", "0") or 0)
        if env.get("SLURM_ARRAY_TASK_COUNT"):
            count = int(env["SLURM_ARRAY_TASK_COUNT"])
        elif env.get("SLURM_ARRAY_TASK_MAX"):
            count = int(env["SLURM_ARRAY_TASK_MAX"]) - lo + 1
        else:
            return None, None
    except ValueError:
        raise ConfigError("SLURM_ARRAY_TASK_* variables are not integers: "
                          f"ID={tid!r} MIN={env.get('SLURM_ARRAY_TASK_MIN')!r} "
                          f"COUNT={env.get('SLURM_ARRAY_TASK_COUNT')!r}") from None
    return count, task - lo


def plan(n_items: int, num_shards: int | None = None, shard_index: int | None = None,
         shard_size: int | None = None, env: Mapping[str, str] | None = None) -> tuple[int, list[int]]:
    """Decide (num_shards, shard indices this process runs).

    Explicit `num_shards`/`shard_index` win; else SLURM array variables; else
    ``ceil(n_items / shard_size)`` shards (default size 1000), all run by this process.
    """
    s_count, s_index = slurm_shard(env)
    if num_shards is None and shard_index is None and s_count is not None:
        num_shards, shard_index = s_count, s_index
    if num_shards is None:
        size = shard_size or DEFAULT_SHARD_SIZE
        if size < 1:
            raise ConfigError(f"run.shard_size must be >= 1, got {size}")
        num_shards = max(1, math.ceil(n_items / size))
    if num_shards < 1:
        raise ConfigError(f"run.num_shards must be >= 1, got {num_shards}")
    if shard_index is None:
        return num_shards, list(range(num_shards))
    if not 0 <= shard_index < num_shards:
        raise ConfigError(f"run.shard_index {shard_index} is outside 0..{num_shards - 1}")
    return num_shards, [shard_index]
