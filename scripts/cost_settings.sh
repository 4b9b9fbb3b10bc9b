#!/usr/bin/env bash
# Wall time and env steps to 0.95 on InvertedPendulum-v5 for the main job's default and for cheaper
# settings of the algorithm's own knobs (configs/cost/): a cheaper iteration that needs more of them may
# lose. One process per run (--serial: the same strict schedule as `make run`, without Ray's start), one
# run after the other, seed by seed, so each setting meets the same machine as the default beside it.
#   bash scripts/cost_settings.sh OUT_ROOT [SEEDS...]
# A run whose summary.json exists is skipped; then: vgaifoso report OUT_ROOT --out DIR
set -euo pipefail
out=${1:?usage: cost_settings.sh OUT_ROOT [SEEDS...]}; shift
seeds=${*:-0 1 2}
bin=$(dirname "$0")/../.venv/bin
for seed in $seeds; do
  for config in configs/main.toml configs/cost/*.toml; do
    name=$(basename "$config" .toml)
    run="$out/$name/vgaifo-so-s$seed"
    mkdir -p "$out/$name"
    [ -f "$run/summary.json" ] && continue
    rm -rf "$run"   # a run cut short is started over: its wall time must be one run's
    "$bin/vgaifoso" train --serial --algo vgaifo-so --env InvertedPendulum-v5 --config "$config" \
      --seed "$seed" --out "$run" > "$run.log" 2>&1 || { echo "failed: $run (see $run.log)"; exit 1; }
    echo "$name seed $seed: $(tail -1 "$run.log" | cut -c1-200)"
  done
done
