#!/bin/bash
# Multi-node, multi-GPU training of one egopose stage under SLURM, requeued on preemption.
#
#   sbatch --nodes=2 --gpus-per-node=4 --ntasks-per-node=4 launch/slurm/train.sbatch conf/heatmap.yaml [extra CLI args]
#
# Lightning's SLURM plugin sees SIGUSR1 90 s before the time limit (--signal), saves
# <default_root_dir>/hpc_ckpt_N.ckpt and requeues the job; the requeued job resumes from it by itself
# (do NOT pass --ckpt_path here, that disables the automatic resume). config.yaml is overwritten on
# requeue (save_config_kwargs overwrite=True). hpc checkpoints are never deleted by Lightning: a later
# run with the same default_root_dir resumes from them too, so give every experiment its own run dir.
#SBATCH --job-name=egopose
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=8
#SBATCH --mem=0
#SBATCH --time=24:00:00
#SBATCH --signal=SIGUSR1@90
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=runs/slurm/%x-%j.out

set -euo pipefail
CONFIG=${1:?usage: sbatch launch/slurm/train.sbatch CONFIG.yaml [extra egopose fit args]}
shift
cd "${SLURM_SUBMIT_DIR:-.}"
RUN_DIR=${RUN_DIR:-runs/$(basename "$CONFIG" .yaml)-$SLURM_JOB_ID}
mkdir -p runs/slurm

# one task per GPU; Lightning reads ranks, world size and the master address from SLURM
srun --kill-on-bad-exit=1 .venv/bin/egopose fit \
  --config "$CONFIG" \
  --config conf/trainer/ddp.yaml \
  --trainer.num_nodes "$SLURM_NNODES" \
  --trainer.devices "$SLURM_NTASKS_PER_NODE" \
  --trainer.default_root_dir "$RUN_DIR" \
  "$@"
