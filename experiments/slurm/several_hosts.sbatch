#!/bin/bash
# One run over several hosts under SLURM: one process per node (per task), JAX's cluster detection
# (`--distributed`) reads the node list, the number of tasks and each task's rank from SLURM.
#   sbatch experiments/slurm/several_hosts.sbatch walker_walk /shared/runs/walker_walk_8seeds
#SBATCH --job-name=cibc-hosts
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=1
#SBATCH --cpus-per-task=8
#SBATCH --time=12:00:00
#SBATCH --requeue
set -eu
task=${1:-walker_walk}; out=${2:-runs/${task}_hosts}
# A requeued job continues its run (the same processes: --resume keeps the number of seeds and hosts).
if [ -f "$out/config.json" ]; then args=(--resume "$out"); else args=(--task "$task" --seeds 8 --out "$out"); fi
srun python -m cibc_jax.train "${args[@]}" --distributed --no-progress
