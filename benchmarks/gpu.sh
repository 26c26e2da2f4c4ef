#!/usr/bin/env bash
# Both precisions on a GPU (issue 17), a few minutes: the report's largest program
# (Acrobot-v1 DQN, hidden 512, batch 128, 10 members) and CartPole-v1 DQN (hidden 256,
# batch 64, 5 members), float32 against bfloat16 products (tensor cores), side by side.
#
#     bash benchmarks/gpu.sh            # on the GPU machine, from the project root
#
# Needs JAX's CUDA build: `pip install -e '.[cuda]'` (or a venv carried to the machine
# that has it). Prints the device, then benchmarks/precision.py's table. Not yet run: no
# GPU has been lent since this script was written (docs/precision.md).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
"$PY" -c "import jax; print(jax.devices())"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
timeout 540 "$PY" benchmarks/precision.py --rows report-largest dqn-h256 --rounds 6 --seconds 6
