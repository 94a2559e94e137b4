#!/usr/bin/env bash
# Resume the ten-task training run (docs/model-card.md, "The ten-task run") on a fresh checkout:
# 1. record the train demos again from the reference manifest (only the seeds the first
#    generation kept; two processes, the tasks split so that each takes about half the time);
# 2. continue training from checkpoints/ten_task/checkpoint.pt, in fp32 on a CPU without AMX
#    (bf16 autocast is emulated there and ~2.75x slower), for at most TRAIN_MINUTES.
# Every stage resumes: demo generation skips the episodes already on disk, training continues at
# the saved step (checkpointed every 100 steps, atomically). Afterwards commit the state with
#   cp runs/ten_task/checkpoint.pt runs/ten_task/policy_step*.pt checkpoints/ten_task/
#   cp -r runs/ten_task/logs checkpoints/ten_task/
#
# Usage: TRAIN_MINUTES=90 bash scripts/resume_ten_task.sh   (NICE=19 lets other jobs go first)
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
TRAIN_MINUTES=${TRAIN_MINUTES:-60}
NICE=${NICE:-19}
LOGS=${LOGS:-runs/ten_task_logs}
mkdir -p "$LOGS"

# The demos the run trained on, in two processes on disjoint tasks (run_study.sh's long_demos:
# the same reference manifest, the split balanced by per-task recording times).
NICE=$NICE bash scripts/run_study.sh long_demos >>"$LOGS/demos.log" 2>&1

mkdir -p runs/ten_task
if [ ! -f runs/ten_task/checkpoint.pt ]; then
  cp checkpoints/ten_task/checkpoint.pt runs/ten_task/
  cp -r checkpoints/ten_task/logs runs/ten_task/
fi
BF16=false
if grep -q amx_bf16 /proc/cpuinfo; then BF16=true; fi
nice -n "$NICE" "$BIN/python" recipes/train.py resume=true threads=2 bf16=$BF16 \
  time_limit_minutes="$TRAIN_MINUTES" progress=false >>"$LOGS/train.log" 2>&1
