#!/usr/bin/env bash
# The mechanism checks of docs/MECHANISMS.md: are CDPP's mechanisms active, at two reward scales
# and on cheetah-run, with the paper's fixed temperatures and with eta=auto beta=auto?
# Each run writes docs/runs/mechanisms/<name>/ (metrics.csv, config.yaml, stdout.log).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
OUT=docs/runs/mechanisms
run() {
  local name=$1; shift
  mkdir -p "$OUT/$name"
  OMP_NUM_THREADS=1 "$PY" examples/cdpp.py "$@" hydra.run.dir="$OUT/$name" > "$OUT/$name/stdout.log" 2>&1
  rm -rf "$OUT/$name/checkpoints" "$OUT/$name/.hydra"
}
PENDULUM="env=Pendulum-v1 collector.total_frames=4000 collector.init_random_frames=1000 logger.eval_iter=1000"
for scale in 0.01 100; do
  run "pendulum_paper_scale$scale" $PENDULUM algo=cdpp_paper env.reward_scale=$scale
  run "pendulum_auto_scale$scale" $PENDULUM algo=cdpp_auto env.reward_scale=$scale
done
CHEETAH="env=cheetah-run collector.total_frames=12000 logger.eval_iter=6000"
run cheetah_run_paper $CHEETAH algo=cdpp_paper
run cheetah_run_default $CHEETAH  # the preset's default: eta=auto beta=auto
