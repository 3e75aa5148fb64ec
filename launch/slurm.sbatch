#!/usr/bin/env bash
# Multi-node GPU training under SLURM: one process per node driving all of that node's GPUs.
#   sbatch --nodes=8 launch/slurm.sbatch --config configs/pretrain.py --workdir /runs/pt1
# The coordinator is the first node of the allocation; every process gets the same command. Resubmitting the
# same job resumes from the latest checkpoint in the workdir (a path every node sees). SIGTERM (preemption,
# scancel, time limit via --signal) makes each process save a final checkpoint before exiting.
#SBATCH --job-name=xvla_jax
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --signal=B:TERM@300
#SBATCH --output=%x-%j.out
set -euo pipefail
# Activate the environment that has `pip install -e .` and a CUDA build of jax (e.g. jax[cuda12]) here.
if [[ -n "${XVLA_VENV:-}" ]]; then . "$XVLA_VENV/bin/activate"; fi
HEAD=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n1)
PORT=${XVLA_COORDINATOR_PORT:-29500}
export JAX_COORDINATOR_ADDRESS="$HEAD:$PORT"
export JAX_NUM_PROCESSES="$SLURM_NNODES"
# JAX_PROCESS_ID comes from SLURM_PROCID inside srun (one task per node).
srun --kill-on-bad-exit=1 bash -c 'JAX_PROCESS_ID=$SLURM_PROCID exec python -m xvla_jax.train "$@"' _ "$@" &
wait $!
