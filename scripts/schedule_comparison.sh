#!/usr/bin/env bash
# Steps and wall time to 0.95 on InvertedPendulum-v5 under the strict and the overlapped schedule, as
# `make run` trains (Ray, 2 workers x 2 envs), seeds 0-2, one run after the other; then the report.
#   bash scripts/schedule_comparison.sh OUT_ROOT [SEEDS...]
set -euo pipefail
out=${1:?usage: schedule_comparison.sh OUT_ROOT [SEEDS...]}; shift
seeds=${*:-0 1 2}
bin=$(dirname "$0")/../.venv/bin
for seed in $seeds; do
  for schedule in strict overlap; do
    config=configs/main.toml
    [ "$schedule" = overlap ] && config=configs/schedules/main_overlap.toml
    run="$out/$schedule/vgaifo-so-s$seed"
    mkdir -p "$out/$schedule"
    [ -f "$run/summary.json" ] && continue
    "$bin/vgaifoso" train --algo vgaifo-so --env InvertedPendulum-v5 --config "$config" --seed "$seed" \
      --workers 2 --envs-per-worker 2 --out "$run" > "$run.log" 2>&1 || { echo "failed: $run (see $run.log)"; exit 1; }
    echo "$schedule seed $seed: $(tail -1 "$run.log" | cut -c1-200)"
  done
done
