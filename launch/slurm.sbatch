#!/usr/bin/env bash
# Train on a SLURM GPU cluster: one task per GPU; jax.distributed.initialize() reads the SLURM
# environment (coordinator = first node), and each process reads its slice of the data.
#
#   sbatch --nodes=4 launch/slurm.sbatch [extra ipjax.train flags...]
#   e.g. sbatch --nodes=4 launch/slurm.sbatch --config.mesh.fsdp=-1 --config.data.batch_size=128
#
#SBATCH --job-name=ipjax-pretrain
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=12
#SBATCH --time=48:00:00
#SBATCH --signal=TERM@120
#SBATCH --requeue
#SBATCH --output=logs/%x-%j.out
set -euo pipefail
CONFIG=${CONFIG:-configs/pretrain.py}
WORKDIR=${WORKDIR:-runs/pretrain-$SLURM_JOB_ID}
# --signal=TERM@120 sends SIGTERM two minutes before the time limit: ipjax.train saves and exits,
# and --requeue restarts the job, which resumes from the newest checkpoint in WORKDIR.
srun --kill-on-bad-exit=1 python -m ipjax.train --config "$CONFIG" --workdir "$WORKDIR" "$@"
