#!/usr/bin/env bash
# Regenerates twin_default.toml, the shipped terrain library, with rollmap's own commands:
# 10 m straights on each twin terrain at the paper's seven speeds, each with its own seed (101, 102,
# ...: the twin draws its noise per sample index, so runs of one seed would share one noise stream and
# the speeds would be nested averages of one realisation), then `rollmap calibrate terrain` per surface.
# Usage: services/estimator/libraries/regenerate_twin_default.sh [ROLLMAP] (default: rollmap on PATH)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
rollmap="${1:-rollmap}"
profile="$here/../profiles/paper_ddr.toml"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
library="$work/twin_default.toml"  # built aside, moved into place only when complete
seed=101
for terrain in polished_cement tar_road rubber_carpet gravel grass sand; do
  logs=()
  for speed in 0.05 0.1 0.2 0.3 0.4 0.5 0.6; do
    "$rollmap" sim --profile "$profile" --straight "$speed" --distance 10 --world "$terrain" --seed "$seed" \
      --format rmlog --out "$work/$terrain-$speed" >/dev/null
    logs+=("$work/$terrain-$speed/log.rmlog")
    seed=$((seed + 1))
  done
  "$rollmap" calibrate terrain --label "$terrain" --profile "$profile" --library "$library" "${logs[@]}"
done
mv "$library" "$here/twin_default.toml"
