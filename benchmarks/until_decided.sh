#!/usr/bin/env bash
# The seed study's claims, seeds until decided: `rlsweep report --until-decided`, timed,
# beside the same grid at a fixed number of seeds (the design's last look).
#
#     bash benchmarks/until_decided.sh                  # REINFORCE's four presets, 500 episodes
#     GRID=quick bash benchmarks/until_decided.sh       # all eight presets on the quick budget
#     GRID=full bash benchmarks/until_decided.sh        # all eight at 500 episodes: a GPU's work
#     FIXED=0 bash benchmarks/until_decided.sh          # without the fixed-seeds run
#
# REINFORCE's presets take minutes on a 2-core CPU. The DQN presets at 500 episodes take
# hours per look there and minutes on a GPU: run GRID=full where one is lent (with JAX's
# CUDA build, `pip install -e '.[cuda]'`). OUT keeps the runs, so a rerun trains nothing
# already trained; each report prints its looks and writes OUT/<grid>/index.html.
set -euo pipefail
cd "$(dirname "$0")/.."
RLSWEEP=${RLSWEEP:-.venv/bin/rlsweep}
OUT=${OUT:-runs/until-decided}
GRID=${GRID:-reinforce}
FIXED=${FIXED:-1}
case "$GRID" in
  reinforce) grid=(--only cartpole-reinforce cartpole-reinforce-td0 acrobot-reinforce
                   acrobot-reinforce-td0); MAX_SEEDS=${MAX_SEEDS:-30} ;;
  quick) grid=(--quick); MAX_SEEDS=${MAX_SEEDS:-15} ;;
  full) grid=(); MAX_SEEDS=${MAX_SEEDS:-30} ;;
  *) echo "GRID: reinforce, quick or full" >&2; exit 2 ;;
esac
run() {  # name, then the report's options; prints its wall time
  local name=$1; shift
  local start; start=$(date +%s)
  "$RLSWEEP" report "${grid[@]}" --out "$OUT/$GRID-$name" --quiet "$@"
  echo "== $GRID-$name: $(( $(date +%s) - start )) s"
}
run until-decided --until-decided --max-seeds "$MAX_SEEDS"
if [ "$FIXED" = 1 ]; then run "fixed-$MAX_SEEDS" --seeds "$MAX_SEEDS"; fi
