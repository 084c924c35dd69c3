#!/bin/bash
# Multi-node, multi-GPU training of one egopose stage under SLURM, requeued on preemption. Submit from the
# repository root (the log, .venv and runs/ are relative to it):
#
#   sbatch --nodes=2 --gpus-per-node=4 --ntasks-per-node=4 launch/slurm/train.sbatch conf/heatmap.yaml [extra CLI args]
#   HEATMAP_CKPT=runs/heatmap-123/checkpoints/best.ckpt LIFTER_CKPT=runs/lifting-124/checkpoints/best.ckpt \
#     sbatch launch/slurm/train.sbatch conf/end_to_end.yaml --config conf/data/xr_egopose_mix.yaml
#
# SIGUSR1 arrives 90 s before the time limit (--signal), SIGTERM on preemption; egopose (training/slurm.py
# SlurmRequeue) stops every rank at the same training step and saves <run dir>/hpc_ckpt_N.ckpt (and runs `scontrol
# requeue` for SIGUSR1); a requeued job (time limit, preemption, node failure) resumes from the run directory's
# newest checkpoint, hpc or checkpoints/last.ckpt, by itself (do NOT pass --ckpt_path here, that disables it).
# RUN_DIR (default runs/<config>-<job id>) stays the same across requeues (same job id); give every experiment its
# own. See docs/cluster.md.
# The log is <submit dir>/<job name>-<job id>.out: SLURM opens it before this script runs, so it must be in a
# folder that exists then. One CPU per DataLoader worker plus one for the rank: --data.num_workers is set to
# SLURM_CPUS_PER_TASK - 1.
#SBATCH --job-name=egopose
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=9
#SBATCH --mem=0
#SBATCH --time=24:00:00
#SBATCH --signal=SIGUSR1@90
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=%x-%j.out

set -euo pipefail
CONFIG=${1:?usage: sbatch launch/slurm/train.sbatch CONFIG.yaml [extra egopose fit args]}
shift
cd "${SLURM_SUBMIT_DIR:-.}"
RUN_DIR=${RUN_DIR:-runs/$(basename "$CONFIG" .yaml)-$SLURM_JOB_ID}
CPUS=${SLURM_CPUS_PER_TASK:-9}
export SRUN_CPUS_PER_TASK=$CPUS  # Slurm >= 22.05: srun no longer inherits --cpus-per-task from sbatch
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}

# end to end starts from the two stage checkpoints: the config's defaults (runs/heatmap/..., runs/lifting/...) are
# not where sbatch runs write theirs, so they must be given (HEATMAP_CKPT / LIFTER_CKPT or the init args)
STAGES=()
if [[ $(basename "$CONFIG") == end_to_end* ]]; then
  for pair in heatmap_checkpoint:HEATMAP_CKPT lifter_checkpoint:LIFTER_CKPT; do
    arg=--model.init_args.${pair%%:*} var=${pair#*:}
    if [[ " $* " != *" $arg "* ]]; then
      path=${!var:-}
      if [[ -z $path || ! -f $path ]]; then
        echo "train.sbatch: $CONFIG needs $var (or $arg): a stage checkpoint file, got '${path}'" >&2
        exit 2
      fi
      STAGES+=("$arg" "$path")
    fi
  done
fi

# one task per GPU; Lightning reads ranks, world size and the master address from SLURM
srun --kill-on-bad-exit=1 .venv/bin/egopose fit \
  --config "$CONFIG" \
  --config conf/trainer/ddp.yaml \
  --trainer.num_nodes "$SLURM_NNODES" \
  --trainer.devices "$SLURM_NTASKS_PER_NODE" \
  --trainer.default_root_dir "$RUN_DIR" \
  --data.num_workers "$((CPUS - 1))" \
  "${STAGES[@]}" \
  "$@"
