#!/usr/bin/env bash
# d2reg's ML estimator beside GTSAM on the paper's whole grid: 3 sigma_depth x 3 sigma_image x
# 4 checkpoints (a checkpoint M is the first M steps of the seed's 1000-step run: the simulator
# draws step by step, so `--steps M` is that prefix), SEEDS seeds per cell. Both solve the same
# observation files; GTSAM starts from d2reg's own starting poses (its JSON's initial_poses).
#
#   bash benches/peers/cameras_grid.sh [SEEDS=20] [DIR=/tmp/d2reg-cameras-grid]
#   (needs target/release/d2reg and /work/venv-peers with gtsam, see cameras_gtsam.py)
set -euo pipefail
cd "$(dirname "$0")/../.."
seeds="${1:-20}"
dir="${2:-/tmp/d2reg-cameras-grid}"
py="${PYTHON:-/work/venv-peers/bin/python}"
bin=target/release/d2reg
mkdir -p "$dir"
for sd in 0.2 0.4 1.0; do
  for si in 0.05 0.1 0.2; do
    for m in 250 500 750 1000; do
      cell="d${sd}_i${si}_m${m}"
      for seed in $(seq 1 "$seeds"); do
        obs="$dir/obs_${cell}_${seed}.csv"
        "$bin" cameras simulate --sigma-depth "$sd" --sigma-image "$si" --steps "$m" --seed "$seed" \
          --out "$obs" --truth "$dir/truth_${cell}_${seed}.json" >/dev/null
        "$bin" cameras estimate "$obs" --truth "$dir/truth_${cell}_${seed}.json" --method ml \
          --json "$dir/d2reg_${cell}_${seed}.json" >/dev/null 2>&1
      done
    done
  done
done
"$py" benches/peers/cameras_gtsam.py --grid "$dir" --repeat 3 --json "$dir/grid.json"
