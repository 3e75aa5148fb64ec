#!/usr/bin/env bash
# Run one training command on every worker of a Cloud TPU VM pod slice.
#   launch/tpu_pod.sh TPU_NAME ZONE [PROJECT] -- --config configs/pretrain.py --workdir gs://bucket/run1
# Copies this checkout to each worker, sets up a venv with the TPU build of jax, then runs
# `python -m xvla_jax.train ARGS` on all workers at once (`--worker=all`). jax.distributed auto-detects the pod
# (xvla_jax/distributed.py); each worker reads its own shard of every dataset. Re-running the same command resumes
# from the latest checkpoint in the workdir (use a bucket path: every worker must see the same workdir).
set -euo pipefail
TPU=${1:?usage: launch/tpu_pod.sh TPU_NAME ZONE [PROJECT] -- train args...}
ZONE=${2:?zone required}
shift 2
PROJECT_FLAG=()
if [[ "${1:-}" != "--" && -n "${1:-}" ]]; then PROJECT_FLAG=(--project "$1"); shift; fi
[[ "${1:-}" == "--" ]] && shift
ARGS=$(printf '%q ' "$@")
SRC=$(cd "$(dirname "$0")/.." && pwd)
REMOTE_DIR=xvla_jax_src
gcs() { gcloud compute tpus tpu-vm "$@" "$TPU" --zone "$ZONE" "${PROJECT_FLAG[@]}"; }

tar -C "$SRC" --exclude=.git --exclude='workdir*' -czf /tmp/xvla_jax_src.tgz .
gcloud compute tpus tpu-vm scp /tmp/xvla_jax_src.tgz "$TPU":/tmp/ --zone "$ZONE" "${PROJECT_FLAG[@]}" --worker=all
gcs ssh --worker=all --command "
  set -e
  mkdir -p ~/$REMOTE_DIR && tar -C ~/$REMOTE_DIR -xzf /tmp/xvla_jax_src.tgz
  cd ~/$REMOTE_DIR
  if [ ! -d .venv ]; then python3 -m venv .venv; fi
  . .venv/bin/activate
  pip install -q -U pip
  pip install -q -e . 'jax[tpu]>=0.10.2,<0.11' -f https://storage.googleapis.com/jax-releases/libtpu_releases.html
  python -m xvla_jax.train $ARGS
"
