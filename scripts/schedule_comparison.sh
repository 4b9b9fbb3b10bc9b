#!/usr/bin/env bash
# The strict and the overlapped schedule side by side on the Ray engine (2 workers x 2 envs), one run after
# the other, seed by seed:
#   ip:      InvertedPendulum-v5 as `make run` trains (configs/main.toml), stopping at 0.95
#   swimmer: Swimmer-v5 at 300k env steps (configs/swimmer.toml)
#   bash scripts/schedule_comparison.sh ip|swimmer OUT_ROOT [SEEDS...]
# A run whose summary.json exists is skipped, so the script resumes where it stopped.
set -euo pipefail
task=${1:?usage: schedule_comparison.sh ip|swimmer OUT_ROOT [SEEDS...]}
out=${2:?usage: schedule_comparison.sh ip|swimmer OUT_ROOT [SEEDS...]}; shift 2
case "$task" in
  ip) env=InvertedPendulum-v5; strict=configs/main.toml; overlap=configs/schedules/main_overlap.toml ;;
  swimmer) env=Swimmer-v5; strict=configs/swimmer.toml; overlap=configs/schedules/swimmer_overlap.toml ;;
  *) echo "schedule_comparison.sh: task must be ip or swimmer, not '$task'" >&2; exit 2 ;;
esac
seeds=${*:-0 1 2}
bin=$(dirname "$0")/../.venv/bin
for seed in $seeds; do
  for schedule in strict overlap; do
    config=$strict
    [ "$schedule" = overlap ] && config=$overlap
    run="$out/$schedule/vgaifo-so-s$seed"
    mkdir -p "$out/$schedule"
    [ -f "$run/summary.json" ] && continue
    if [ -f "$run/run.json" ]; then
      args=(--resume "$run")
    else
      args=(--algo vgaifo-so --env "$env" --config "$config" --seed "$seed" --out "$run")
    fi
    "$bin/vgaifoso" train "${args[@]}" --workers 2 --envs-per-worker 2 >> "$run.log" 2>&1 \
      || { echo "failed: $run (see $run.log)"; exit 1; }
    echo "$schedule seed $seed: $(tail -1 "$run.log" | cut -c1-200)"
  done
done
