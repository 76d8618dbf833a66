#!/bin/bash
# facesynth over a big dataset as a SLURM array: task i detects the landmarks of shard i of the
# manifest, then renders shard i (N array tasks = N shards; facesynth reads SLURM_ARRAY_TASK_ID
# and the array's size). Every step is resumable: resubmitting the same array after a
# preemption, a time limit, a cancelled or requeued task redoes only what is unfinished, and
# with RETRY_FAILED=1 also the items that failed.
#
#   sbatch --array=0-499 [-c 8] [--mem-per-cpu=2G] scripts/slurm_render.sbatch MANIFEST LANDMARKS OUT [ROOT]
#
# Arguments, or the environment variables of the same names (arguments win):
#   MANIFEST   image manifest (CSV/TSV with a path column, a plain list, or IJB-A metadata)
#   LANDMARKS  landmarks folder. Made here by the array's tasks, unless it already is a finished
#              `facesynth landmarks` output (made with any shard count: it is used as it is), a
#              folder of .pts files or one landmarks .npz file.
#   OUT        render output folder
#   ROOT       folder relative manifest paths resolve against (default: the manifest's folder)
# Environment only (defaults in brackets):
#   TABLES            baked tables from `facesynth bake` [tables]
#   CONFIG            render config YAML [none: facesynth's defaults, which configs/render.yaml lists]
#   LANDMARKS_CONFIG  landmarks config YAML [none]
#   WRITER            files | tar [tar: one WebDataset shard per task, for millions of outputs]
#   WORKERS           processes per task [the task's CPU allocation: SLURM_CPUS_PER_TASK, -c]
#   RETRY_FAILED      1: retry items that failed in earlier runs [0]
#   LOG_DIR           each task's log file goes here, created [logs]
#   FACESYNTH         the facesynth command [facesynth]; PYTHON for a helper check [python3]
#   EXTRA_ARGS        more options for both steps, e.g. "--set image.max_decode_pixels=8000000"
# Relative paths are relative to the folder sbatch was run from (any folder works).
#
#SBATCH --job-name=facesynth-render
#SBATCH --output=%x-%A_%a.out
#SBATCH --mem-per-cpu=1500M
#SBATCH --requeue
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"

MANIFEST=${1:-${MANIFEST:-}}; LANDMARKS=${2:-${LANDMARKS:-}}; OUT=${3:-${OUT:-}}; ROOT=${4:-${ROOT:-}}
: "${MANIFEST:?give MANIFEST (argument 1)}" "${LANDMARKS:?give LANDMARKS (argument 2)}" "${OUT:?give OUT (argument 3)}"
TABLES=${TABLES:-tables}
WRITER=${WRITER:-tar}
FACESYNTH=${FACESYNTH:-facesynth}
PYTHON=${PYTHON:-python3}
LOG_DIR=${LOG_DIR:-logs}
CPUS=${SLURM_JOB_CPUS_PER_NODE:-1}
WORKERS=${WORKERS:-${SLURM_CPUS_PER_TASK:-${CPUS%%[(,]*}}}

mkdir -p "$LOG_DIR"
LOG="$LOG_DIR/${SLURM_JOB_NAME:-facesynth-render}-${SLURM_ARRAY_JOB_ID:-${SLURM_JOB_ID:-local}}_${SLURM_ARRAY_TASK_ID:-0}.log"
echo "facesynth: task ${SLURM_ARRAY_TASK_ID:-0} on $(hostname), log: $LOG"
exec >>"$LOG" 2>&1
echo "== $(date -Is) task ${SLURM_ARRAY_TASK_ID:-0} of job ${SLURM_ARRAY_JOB_ID:-${SLURM_JOB_ID:-}} (restart ${SLURM_RESTART_COUNT:-0}) on $(hostname), $WORKERS workers"

common=(--manifest "$MANIFEST" --workers "$WORKERS" --log-json)
[ -n "$ROOT" ] && common+=(--root "$ROOT")
[ "${RETRY_FAILED:-0}" = 1 ] && common+=(--retry-failed)
# shellcheck disable=SC2206  # EXTRA_ARGS is split on purpose
extra=(${EXTRA_ARGS:-})

# Landmarks of this task's shard, unless LANDMARKS is given already made. A task waits for a
# landmarks shard another task holds (a requeued task and its resubmission): render must not
# start before its landmarks exist.
given=$("$PYTHON" - "$LANDMARKS" <<'PY'
import json, os, sys
d = sys.argv[1]
if os.path.isfile(d) or (os.path.isdir(d) and not os.path.isdir(os.path.join(d, "shards"))):
    print("given" if os.path.exists(d) and (os.path.isfile(d) or os.listdir(d)) else "")
    sys.exit()
try:
    n = int(json.load(open(os.path.join(d, "shards", "plan.json")))["num_shards"])
except (OSError, ValueError, KeyError, TypeError):
    sys.exit()
done = os.path.join(d, "shards", "shard-{:05d}.done.json")
print("given" if all(os.path.exists(done.format(i)) for i in range(n)) else "")
PY
)
if [ "$given" = given ]; then
  echo "landmarks: using $LANDMARKS as it is"
else
  lm_config=(); [ -n "${LANDMARKS_CONFIG:-}" ] && lm_config=(--config "$LANDMARKS_CONFIG")
  "$FACESYNTH" landmarks "${lm_config[@]}" "${common[@]}" --out "$LANDMARKS" --wait-locked "${extra[@]}"
fi

config=(); [ -n "${CONFIG:-}" ] && config=(--config "$CONFIG")
"$FACESYNTH" render "${config[@]}" "${common[@]}" --landmarks "$LANDMARKS" --tables "$TABLES" --out "$OUT" \
    --set "render.writer=$WRITER" "${extra[@]}"
echo "== $(date -Is) task ${SLURM_ARRAY_TASK_ID:-0} finished"
