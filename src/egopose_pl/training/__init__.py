"""Training plumbing: checkpoints (weights-only reads, best / periodic saves), SLURM requeue, the CSV logger,
training-time callbacks."""
