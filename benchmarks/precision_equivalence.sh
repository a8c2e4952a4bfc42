#!/usr/bin/env bash
# Learning equivalence of algo.mc_dtype=float32 and bfloat16 (benchmarks/results/precision_*/README.md):
# the same seeds, the same code, one run per precision and seed, the two precisions side by side.
# CDPP with automatic temperatures (algo=cdpp_auto), so that both mechanisms are active and the
# bfloat16 rounding of the Monte Carlo target can show in what they do.
#   Pendulum-v1:    seeds 0 1 2, 15k frames, eager (the app's default compile=false)
#   HalfCheetah-v5: seeds 0 1,   50k frames, compile=true
# Results: benchmarks/results/precision_<task>/<mc_dtype>/; read them with
#   python benchmarks/precision_pairs.py benchmarks/results/precision_pendulum15k
# Usage: bash benchmarks/precision_equivalence.sh [pendulum|halfcheetah] [seeds...]
# The command resumes stopped runs (run_suite.py); set BUFFER_CACHE=<dir> to dump the replay
# buffers with the checkpoints, so that a resumed run continues on the same data.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
RESULTS=${RESULTS:-benchmarks/results}
task=${1:-pendulum}
shift || true

run() {  # run <suite> <mc_dtype> <options...> -- <overrides...>
  local suite=$1 dtype=$2
  shift 2
  local cache=()
  [ -z "${BUFFER_CACHE:-}" ] || cache=(--buffer-cache "$BUFFER_CACHE/$suite/$dtype")
  "$PY" benchmarks/run_suite.py --suite "$suite/$dtype" --results "$RESULTS" --algos cdpp_auto \
    --jobs 1 "${cache[@]}" "$@" "algo.mc_dtype=$dtype"
}

case "$task" in
  pendulum)
    [ $# -gt 0 ] || set -- 0 1 2
    args=(--task Pendulum-v1 --frames 15000 --eval-iter 1000 --seeds "$@" --)
    run precision_pendulum15k float32 "${args[@]}" &
    run precision_pendulum15k bfloat16 "${args[@]}" &
    ;;
  halfcheetah)
    [ $# -gt 0 ] || set -- 0 1
    args=(--task HalfCheetah-v5 --frames 50000 --eval-iter 5000 --seeds "$@" -- compile=true)
    run precision_halfcheetah50k float32 "${args[@]}" &
    run precision_halfcheetah50k bfloat16 "${args[@]}" &
    ;;
  *)
    echo "precision_equivalence.sh: task must be pendulum or halfcheetah, got '$task'" >&2
    exit 2
    ;;
esac
wait
