#!/usr/bin/env bash
# Regenerates twin_default.toml, the shipped terrain library, with rollmap's own commands: the twin
# runs of `rollmap paper`'s calibration (`straight_jobs(PaperPlan(), "calibration")`: 10 m straights on
# each twin terrain at the paper's seven speeds, each seed spawned from plan seed 101 by role, terrain
# and speed with `twin.seeds.run_seed`, so no two runs share a noise stream and the plan holds the one
# rule), then `rollmap calibrate terrain` per surface.
# Usage: services/estimator/libraries/regenerate_twin_default.sh [ROLLMAP [PYTHON]]
# (defaults: rollmap on PATH; the python beside it, as in its venv, else python3; PYTHON needs numpy)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../../.." && pwd)"
rollmap="${1:-rollmap}"
if [[ $# -ge 2 ]]; then
  python="$2"
else
  python="$(dirname "$(command -v "$rollmap")")/python"
  [[ -x "$python" ]] || python=python3
fi
profile="$here/../profiles/paper_ddr.toml"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
library="$work/twin_default.toml"  # built aside, moved into place only when complete
# One line per terrain: its name, the straights' length in m, then SPEED=SEED for each straight.
plan="$(PYTHONPATH="$repo${PYTHONPATH:+:$PYTHONPATH}" "$python" -c '
from itertools import groupby
from services.estimator.paper_experiments import PaperPlan, straight_jobs
plan = PaperPlan()
for terrain, jobs in groupby(straight_jobs(plan, "calibration"), key=lambda job: job[0]):
    print(terrain, f"{plan.distance_m:g}", *(f"{speed}={seed}" for _, speed, seed in jobs))
')"
while read -r terrain distance runs <&3; do
  logs=()
  for run in $runs; do
    speed="${run%=*}"
    "$rollmap" sim --profile "$profile" --straight "$speed" --distance "$distance" --world "$terrain" \
      --seed "${run#*=}" --format rmlog --out "$work/$terrain-$speed" >/dev/null
    logs+=("$work/$terrain-$speed/log.rmlog")
  done
  "$rollmap" calibrate terrain --label "$terrain" --profile "$profile" --library "$library" "${logs[@]}"
done 3<<< "$plan"
mv "$library" "$here/twin_default.toml"
