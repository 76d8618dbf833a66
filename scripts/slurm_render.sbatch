#!/bin/bash
# Render a big dataset as a SLURM array: one shard per array task, resumable.
# Each task runs shard $SLURM_ARRAY_TASK_ID of $SLURM_ARRAY_TASK_COUNT (facesynth reads both),
# so resubmitting the same array after a preemption or a time limit only redoes unfinished work.
#
#   sbatch --array=0-499 scripts/slurm_render.sbatch casia/manifest.csv casia-landmarks casia-renders
#
#SBATCH --job-name=facesynth-render
#SBATCH --cpus-per-task=8
#SBATCH --mem=8G
#SBATCH --time=01:00:00
#SBATCH --output=logs/%x-%A_%a.out
set -euo pipefail
MANIFEST=${1:?manifest}; LANDMARKS=${2:?landmarks folder}; OUT=${3:?output folder}
TABLES=${TABLES:-tables}

# landmarks first (same shard of the same manifest), then render; both skip finished shards
facesynth landmarks --manifest "$MANIFEST" --out "$LANDMARKS" --log-json
facesynth render --config configs/render.yaml --manifest "$MANIFEST" --landmarks "$LANDMARKS" \
    --tables "$TABLES" --out "$OUT" --set render.writer=tar --log-json
