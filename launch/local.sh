#!/usr/bin/env bash
# N training processes on this machine, each with its own fake CPU devices, talking over loopback (gloo).
#   launch/local.sh N [DEVICES_PER_PROCESS] -- python -m xvla_jax.train --config configs/demo.py --workdir DIR
# Every process runs the same command; jax.distributed is started from the JAX_* variables set here
# (xvla_jax/distributed.py). Logs go to DIR/../ if set, else to stdout with a [pN] prefix. Ctrl-C / SIGTERM
# stops all of them (each saves a final checkpoint on SIGTERM).
set -euo pipefail
N=${1:?usage: launch/local.sh N [DEVICES_PER_PROCESS] -- command...}
shift
DEV=4
if [[ "${1:-}" != "--" && -n "${1:-}" ]]; then DEV=$1; shift; fi
[[ "${1:-}" == "--" ]] && shift
[[ $# -gt 0 ]] || { echo "launch/local.sh: no command given after --" >&2; exit 2; }
PORT=${XVLA_COORDINATOR_PORT:-$(python -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}
pids=()
cleanup() { for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done; }
trap cleanup INT TERM
for ((i = 0; i < N; i++)); do
  JAX_PLATFORMS=cpu \
  XLA_FLAGS="--xla_force_host_platform_device_count=${DEV}" \
  JAX_COORDINATOR_ADDRESS="127.0.0.1:${PORT}" JAX_NUM_PROCESSES="$N" JAX_PROCESS_ID="$i" \
    "$@" > >(sed -u "s/^/[p$i] /") 2>&1 &
  pids+=($!)
done
rc=0
for p in "${pids[@]}"; do wait "$p" || rc=$?; done
exit $rc
