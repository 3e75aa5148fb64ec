#!/usr/bin/env bash
# Accelerator check (< 8 minutes): the 0.9B train step in bf16 at the largest batch that fits and shape a, one JSON
# line each. Run on a GPU machine from the repo root:  bash benchmarks/device_check.sh
# The machine's own jax/flax/optax are used; packages it lacks (ml-collections, grain, ...) are not needed by the
# benchmark path. Wheels carried in .whl/ are installed first if present.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -d .whl ]; then python3 -m pip install --no-deps --no-index --find-links .whl .whl/*.whl >/dev/null 2>&1 || true; fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || true
python3 -c "import jax, flax, optax; print('jax', jax.__version__, 'flax', flax.__version__, 'optax', optax.__version__, jax.devices())"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}"
timeout 420 python3 benchmarks/device_bench.py --shapes b,a --batches "${BATCHES:-64,32,16,8}" --steps 5 --json
