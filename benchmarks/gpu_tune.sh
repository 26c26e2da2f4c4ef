#!/usr/bin/env bash
# Batched trials on a GPU (issue 18, item 5), a few minutes: trials per hour of a DQN
# sweep (the seed's cartpole-dqn-mean space: hidden 64-512, batch 32-128) and of a
# REINFORCE + TD(0) sweep at batch 1 and 16, with and without the median pruner, side by
# side in one run. The goal on an accelerator: batch 16 at least 4x the trials per hour of
# batch 1.
#
#     bash benchmarks/gpu_tune.sh       # on the GPU machine, from the project root
#
# Needs JAX's CUDA build: `pip install -e '.[cuda]'` (or a venv carried to the machine
# that has it). Not yet run: no GPU has been lent since this script was written.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
"$PY" -c "import jax; print(jax.devices())"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
timeout 280 "$PY" benchmarks/tune.py --algo reinforce --trials 32 --episodes 100 --seeds 2 \
    --batches 1 16 --pruners none median
timeout 280 "$PY" benchmarks/tune.py --algo dqn --trials 16 --episodes 60 --seeds 2 \
    --batches 1 16 --pruners none median
