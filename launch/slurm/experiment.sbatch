#!/bin/bash
# One job of an experiment run as a job array (egopose experiment NAME --jobs: the prepare job, one job per seed,
# the report job), on one GPU. Submit from the repository root (.venv and runs/ are relative to it):
#
#   egopose experiment table2 --out runs/table2 --seeds 5 --jobs -- --trainer.accelerator gpu > jobs.txt
#   n=$(wc -l < jobs.txt)
#   prep=$(sbatch --parsable --export=ALL,LINE=1 launch/slurm/experiment.sbatch jobs.txt)
#   seeds=$(sbatch --parsable --dependency=afterok:$prep --array=2-$((n - 1)) launch/slurm/experiment.sbatch jobs.txt)
#   sbatch --dependency=afterok:$seeds --export=ALL,LINE=$n launch/slurm/experiment.sbatch jobs.txt
#
# LINE: the line of JOBS to run, else the array task id. A requeued or resubmitted job resumes: an experiment
# skips its finished runs. The seed jobs share the experiment's folder (each holds its own lock). See
# docs/cluster.md.
#SBATCH --job-name=egopose-experiment
#SBATCH --ntasks=1
#SBATCH --gpus=1
#SBATCH --cpus-per-task=4
#SBATCH --time=12:00:00
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=%x-%A_%a.out

set -euo pipefail
JOBS=${1:?usage: sbatch [--array=A-B] launch/slurm/experiment.sbatch JOBS.txt (egopose experiment ... --jobs)}
cd "${SLURM_SUBMIT_DIR:-.}"
LINE=${LINE:-${SLURM_ARRAY_TASK_ID:-}}
if [[ -z $LINE ]]; then
  echo "experiment.sbatch: set LINE or submit with --array" >&2
  exit 2
fi
COMMAND=$(sed -n "${LINE}p" "$JOBS")
if [[ -z $COMMAND ]]; then
  echo "experiment.sbatch: $JOBS has no line $LINE" >&2
  exit 2
fi
if [[ -d .venv/bin ]]; then
  export PATH="$PWD/.venv/bin:$PATH"
fi
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-${SLURM_CPUS_PER_TASK:-4}}
echo "+ $COMMAND"
exec bash -c "$COMMAND"
