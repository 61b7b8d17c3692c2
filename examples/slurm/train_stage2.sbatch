#!/bin/bash
# Stage 2 of the paper preset on N nodes of 8 GPUs each (docs/clusters.md, "SLURM, several nodes").
#
#   sbatch --nodes=2 examples/slurm/train_stage2.sbatch       # 16 GPUs: one process per GPU
#
# jax.distributed.initialize() (psr train --distributed auto) reads SLURM's variables: the coordinator is the
# first node of the step, the process count SLURM_NTASKS, the process id SLURM_PROCID, and each process
# takes the GPU of its SLURM_LOCALID. So: 8 tasks per node, every task seeing all 8 GPUs of its node (do
# not pass --gpus-per-task, which would hide them). The same command resumes after a preemption or a
# requeue: RUN_DIR's latest checkpoint is the start.
#
#SBATCH --job-name=psr-stage2
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=12
#SBATCH --time=48:00:00
#SBATCH --signal=TERM@300
#SBATCH --requeue
#SBATCH --output=%x-%j.out

set -euo pipefail

: "${DATA:?set DATA to the dataset directory (shared storage or gs://)}"
: "${PI05:?set PI05 to the openpi pi05_base params/ directory}"
: "${TOKENIZER:?set TOKENIZER to paligemma_tokenizer.model}"
: "${STAGE1:?set STAGE1 to the finished Stage-1 run directory}"
OUT=${OUT:-runs/paper_stage2}

# Let XLA use the GPU's memory for the step (its default preallocates 75 %; the plan's peak is per device).
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}

# What to expect before the job waits in the queue: compile the same step for this topology (no GPU needed).
#   psr plan stage2 --preset paper --target gpu:h100x$((SLURM_JOB_NUM_NODES * 8)) --set data.tokenizer=$TOKENIZER

srun --kill-on-bad-exit=1 psr train stage2 --preset paper --distributed auto \
    --data "$DATA" --pi05 "$PI05" --init "$STAGE1" --out "$OUT" \
    --set data.tokenizer="$TOKENIZER"

# Exit 143: a SIGTERM (the --signal above, 5 min before the time limit, or a preemption) checkpointed the
# step in flight; --requeue (or the same sbatch again) resumes from it.
