#!/usr/bin/env bash
# The small sweep behind the default target entropies of eta=auto and beta=auto
# (docs/MECHANISMS.md): Pendulum-v1, 10k steps (1k random), seeds 0 and 1, one run per setting
# and seed, two at a time. Results: benchmarks/results/targets_pendulum10k/<setting>/.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
sweep() {
  local eta=$1 beta=$2
  "$PY" benchmarks/run_suite.py --suite "targets_pendulum10k/eta${eta}_beta${beta}" \
    --task Pendulum-v1 --frames 10000 --eval-iter 1000 --algos cdpp_auto --seeds 0 1 --jobs 1 \
    collector.init_random_frames=1000 algo.eta_target_entropy=$eta algo.beta_target_entropy=$beta
}
(sweep 0.9 0.8; sweep 0.9 0.95) &
(sweep 0.9 0.5; sweep 0.7 0.8) &
wait
