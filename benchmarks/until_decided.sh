#!/usr/bin/env bash
# The seed study's pairwise claims, seeds until decided: each pair of presets trained at
# 5 seeds, then `rlsweep compare A B --until-decided`, timed. REINFORCE without against
# with the TD(0) baseline, and DQN's mean against max aggregation, on CartPole-v1 and
# Acrobot-v1.
#
#     bash benchmarks/until_decided.sh                       # the full budget (500 episodes)
#     ALGOS=reinforce bash benchmarks/until_decided.sh       # minutes on a 2-core CPU
#     EPISODES=20 LOOKS="5 10" OUT=/tmp/ud bash benchmarks/until_decided.sh   # a smoke test
#
# The DQN pairs take hours per look on a 2-core CPU and minutes on a GPU: run them where
# one is lent (with JAX's CUDA build, `pip install -e '.[cuda]'`). Each pair prints its
# looks and verdicts; OUT keeps the runs, so a rerun trains nothing already trained.
set -euo pipefail
cd "$(dirname "$0")/.."
RLSWEEP=${RLSWEEP:-.venv/bin/rlsweep}
OUT=${OUT:-runs/until-decided}
ALGOS=${ALGOS:-"reinforce dqn"}
MAX_SEEDS=${MAX_SEEDS:-30}
EPISODES=${EPISODES:-}
LOOKS=${LOOKS:-}
extra=()
[ -n "$EPISODES" ] && extra+=(--episodes "$EPISODES")
looks=(--max-seeds "$MAX_SEEDS")
[ -n "$LOOKS" ] && looks=(--looks $LOOKS)
for algo in $ALGOS; do
  for env in cartpole acrobot; do
    if [ "$algo" = reinforce ]; then a=$env-reinforce; b=$env-reinforce-td0; names=(none td0)
    else a=$env-dqn-mean; b=$env-dqn-max; names=(mean max); fi
    for p in "$a" "$b"; do
      "$RLSWEEP" train --preset "$p" --seeds 5 "${extra[@]}" --out "$OUT/$p" --quiet >/dev/null
    done
    echo "== $a against $b"
    start=$(date +%s)
    "$RLSWEEP" compare "$OUT/$a" "$OUT/$b" --names "${names[@]}" --until-decided "${looks[@]}" --quiet
    echo "($(( $(date +%s) - start )) s)"
  done
done
