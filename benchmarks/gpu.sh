#!/usr/bin/env bash
# What a GPU machine measures, a few minutes: both precisions on the report's largest
# program (Acrobot-v1 DQN, hidden 512, batch 128, 10 members) and CartPole-v1 DQN (hidden
# 256, batch 64, 5 members), float32 against bfloat16 products (tensor cores), side by
# side; then, on a machine with several GPUs, member-steps/s at 1, 2, 4 and 8 devices
# (benchmarks/devices.py: 64 members sharded over the devices, and the scaling
# efficiency).
#
#     bash benchmarks/gpu.sh            # on the GPU machine, from the project root
#
# Needs JAX's CUDA build: `pip install -e '.[cuda]'` (or a venv carried to the machine
# that has it). Prints the device, then benchmarks/precision.py's table. Not yet run: no
# GPU has been lent since this script was written (docs/precision.md, docs/scaling.md).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
"$PY" -c "import jax; print(jax.devices())"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
timeout 540 "$PY" benchmarks/precision.py --rows report-largest dqn-h256 --rounds 6 --seconds 6
if [ "$("$PY" -c 'import jax; print(jax.local_device_count())')" -gt 1 ]; then
  timeout 400 "$PY" benchmarks/devices.py --members 64 --seconds 10
fi
