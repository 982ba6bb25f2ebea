#!/bin/bash
# README's SLURM recipe: one shard of a collection per array task, then (once every task has
# finished) `ccrig merge`. The shard command is the one `scripts/ray_collect.py` runs:
#
#   jobid=$(sbatch --parsable --array=0-15 --cpus-per-task=4 scripts/slurm_collect.sh \
#       data/pusher --env pusher --episodes 16000 --horizon 50 --seed 0)
#   sbatch --dependency=afterok:$jobid --wrap 'ccrig merge data/pusher data/pusher.shards/*'
#
# OUT (the merged dataset's path) first, then ccrig collect's options. The shards go to
# OUT.shards/I on a filesystem every node sees; a requeued task continues its shard (--resume).
# tests/test_scale_out.py checks this file's syntax and runs it as the tasks of a 2-task array.
#SBATCH --job-name=ccrig-collect
set -euo pipefail
out=$1
shift
i=$SLURM_ARRAY_TASK_ID
n=$SLURM_ARRAY_TASK_COUNT
workers=${SLURM_CPUS_PER_TASK:-1}
ccrig collect "$@" --shard "$i/$n" --workers "$workers" --out "$out.shards/$i" --resume --quiet
