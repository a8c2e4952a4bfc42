#!/usr/bin/env bash
# The prepared GPU check: one script, about five minutes at most on one GPU.
#
#   bash benchmarks/gpu_check.sh                 # on the GPU machine, from the repository root
#   bash benchmarks/gpu_check.sh --dry           # on a CPU: the current environment, tiny sizes
#   bash benchmarks/gpu_check.sh --dry --with-wheels   # a dry run that installs the wheels too
#
# GPU mode installs benchmarks/gpu_wheels/ (benchmarks/gpu_wheels.txt; rebuild the folder with
# benchmarks/fetch_gpu_wheels.sh) offline with --no-deps into a folder of its own put first on
# PYTHONPATH, so the machine's CUDA torch is used and never replaced. Then, each stage under its
# own timeout and within one overall budget, a failed stage leaving the others to run:
#   info      nvidia-smi, device, torch / CUDA and package versions
#   td3       benchmarks/td3_cudagraph_check.py: TD3's policy delay under compile + CUDA graphs
#   e2e_cdpp  examples/cdpp.py algo=cdpp on HalfCheetah-v5, compile=true cudagraphs=true
#   e2e_ddpg  the same with algo=ddpg: env steps/s of both, and their ratio
#   update    benchmarks/update_speed.py --device cuda --all-modes: 12 rows of updates/s
# and writes $OUT/gpu_check.md (default benchmarks/results/gpu_check/), with gpu_check.log (every
# stage's output) and the two runs' metrics CSVs beside it. Exits 1 if a stage did not pass.
# The end-to-end ratio (the GPU goal) is measured before the update benchmark, which gets what is
# left of the budget: an end-to-end run stopped by its timeout still reports the steps/s it
# logged, an update benchmark stopped while timing the rounds it finished.
#
# Settings (environment): GPU_CHECK_BUDGET (seconds for the whole script; GPU 300, dry 900),
# GPU_CHECK_COMMIT (the commit to report where the copy has no .git), PYTHON (GPU: python3),
# GPU_CHECK_UPDATE_BATCHES ("256"; "256 64" if time allows), GPU_CHECK_E2E_FRAMES (20000),
# GPU_CHECK_DRY_COMPILE=1 (dry: compile the update benchmark's contenders and TD3's update with
# Inductor, as on the GPU; minutes on a CPU).
set -euo pipefail

MODE=gpu
WITH_WHEELS=0
for arg in "$@"; do
  case $arg in
    --dry) MODE=dry ;;
    --with-wheels) WITH_WHEELS=1 ;;
    -h | --help)
      sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'
      exit 0
      ;;
    *)
      echo "unknown argument: $arg (see --help)" >&2
      exit 2
      ;;
  esac
done
if [[ $MODE == gpu ]]; then WITH_WHEELS=1; fi

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-python3}"
OUT="${OUT:-$ROOT/benchmarks/results/gpu_check}"
mkdir -p "$OUT"
OUT="$(cd "$OUT" && pwd)"
WORK="$(mktemp -d "${TMPDIR:-/tmp}/gpu_check.XXXXXX")"
SITE="$WORK/site"
LOG="$OUT/gpu_check.log"
: >"$LOG"
rm -f "$OUT/gpu_check.md" "$OUT"/e2e_*_metrics.csv
START=$(date +%s)
export PYTHONUNBUFFERED=1 HYDRA_FULL_ERROR=1 WANDB_MODE=disabled
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"

if [[ $MODE == gpu ]]; then
  BUDGET=${GPU_CHECK_BUDGET:-300}
  # About 5 minutes in all; compiling (tens of seconds per loss) dominates every stage.
  T_INSTALL=30 T_INFO=15 T_TD3=45 T_E2E_CDPP=75 T_E2E_DDPG=60 T_UPDATE=100
  E2E_FRAMES=${GPU_CHECK_E2E_FRAMES:-20000}
  E2E_INIT=1000
  E2E_SKIP=200 # the first two learning batches: compiling and the CUDA-graph capture
  E2E_ARGS=(device=cuda compile=true cudagraphs=true)
  UPDATE_ARGS=(--device cuda --all-modes --batch-sizes ${GPU_CHECK_UPDATE_BATCHES:-256}
    --rounds 3 --seconds 0.5)
  TD3_ARGS=(--device cuda)
else
  BUDGET=${GPU_CHECK_BUDGET:-900}
  export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
  T_INSTALL=120 T_INFO=60 T_TD3=300 T_UPDATE=600 T_E2E_CDPP=180 T_E2E_DDPG=180
  E2E_FRAMES=${GPU_CHECK_E2E_FRAMES:-400}
  E2E_INIT=200
  E2E_SKIP=0
  E2E_ARGS=(device=cpu compile=false)
  UPDATE_ARGS=(--device cpu --all-modes --batch-sizes 64 --rounds 1 --seconds 0.2 --threads 1)
  TD3_ARGS=(--device cpu)
  # Inductor's code generation on a CPU takes minutes for these graphs: by default the dry run
  # times the eager contenders only, and traces TD3's update with aot_eager (the same Dynamo
  # graphs and guards, which decide whether the policy delay holds; no code generated).
  if [[ ${GPU_CHECK_DRY_COMPILE:-0} != 1 ]]; then
    UPDATE_ARGS+=(--no-compile)
    TD3_ARGS+=(--backend aot_eager)
  fi
fi

if [[ -n ${GPU_CHECK_COMMIT:-} ]]; then
  COMMIT=$GPU_CHECK_COMMIT
elif COMMIT=$(git -C "$ROOT" rev-parse --short HEAD 2>/dev/null); then
  [[ -z $(git -C "$ROOT" status --porcelain --untracked-files=no 2>/dev/null) ]] || COMMIT+=" (with uncommitted changes)"
else
  COMMIT="unknown (no .git in this copy: set GPU_CHECK_COMMIT)"
fi

say() { echo "$*" | tee -a "$LOG"; }

# The seconds a stage may take: its own limit, or what is left of the budget (10 s kept back).
limit_for() {
  local want=$1 left=$((BUDGET - ($(date +%s) - START) - 10))
  ((left < want)) && want=$left
  echo "$want"
}

# run_stage NAME LIMIT CMD...: CMD under `timeout`, its output in $WORK/NAME.out and the log;
# NAME.status gets ok, FAILED (exit N), TIMEOUT after N s or skipped (budget spent). Never fails.
# STAGE_LABEL, if set, is what the log and the report show instead of CMD.
run_stage() {
  local name=$1 limit rc=0 t0 status label
  limit=$(limit_for "$2")
  shift 2
  label=${STAGE_LABEL:-$*}
  printf '%s\n' "$label" >"$WORK/$name.cmd"
  if ((limit < 5)); then
    status="skipped (budget spent)"
    echo "$status" >"$WORK/$name.status"
    echo 0 >"$WORK/$name.seconds"
    say "=== $name: $status"
    return 0
  fi
  say "=== $name (limit ${limit} s): $label"
  t0=$(date +%s)
  set +e
  timeout --kill-after=10 "$limit" "$@" 2>&1 | tee "$WORK/$name.out" >>"$LOG"
  rc=${PIPESTATUS[0]}
  set -e
  case $rc in
    0) status=ok ;;
    124 | 137) status="TIMEOUT after ${limit} s" ;;
    *) status="FAILED (exit $rc)" ;;
  esac
  echo "$status" >"$WORK/$name.status"
  echo $(($(date +%s) - t0)) >"$WORK/$name.seconds"
  say "=== $name: $status in $(cat "$WORK/$name.seconds") s"
  if [[ $status != ok ]]; then
    tail -n 15 "$WORK/$name.out" | sed 's/^/    /'
  fi
}

# Installs the listed wheels with --no-deps into $1 (runs in a child bash, under the timeout).
install_wheels() {
  local site=$1 file sha when source wheels=() dist
  local dir="$ROOT/benchmarks/gpu_wheels"
  if [[ ! -d $dir ]]; then
    echo "no $dir: run benchmarks/fetch_gpu_wheels.sh where PyPI is reachable, and carry it"
    return 1
  fi
  while read -r file sha when source; do
    [[ -z ${file:-} || $file == \#* ]] && continue
    if [[ ! -f $dir/$file ]]; then
      echo "missing wheel: $file (rebuild with benchmarks/fetch_gpu_wheels.sh)"
      return 1
    fi
    if [[ $source == pypi && $(sha256sum "$dir/$file" | cut -d' ' -f1) != "$sha" ]]; then
      echo "sha256 mismatch: $file"
      return 1
    fi
    if [[ $when == if-absent ]]; then
      dist=${file%%-*}
      if "$PY" -c 'import importlib.metadata as m, sys; print("kept", sys.argv[1], m.version(sys.argv[1]))' "$dist" 2>/dev/null; then
        continue
      fi
    fi
    wheels+=("$dir/$file")
  done <"$ROOT/benchmarks/gpu_wheels.txt"
  rm -rf "$site"
  echo "installing ${#wheels[@]} wheels into $site"
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir \
    --disable-pip-version-check --target "$site" "${wheels[@]}"
  PYTHONPATH="$site:$PYTHONPATH" "$PY" -c '
import torch, tensordict, torchrl, gymnasium, mujoco, hydra, omegaconf
import torchrl_cdpp.app.trainer
print("imports ok: torch", torch.__version__, "from", torch.__file__)
print("torchrl", torchrl.__version__, "tensordict", tensordict.__version__,
      "gymnasium", gymnasium.__version__, "mujoco", mujoco.__version__)
'
}

say "gpu_check.sh: mode $MODE, budget ${BUDGET} s, python $PY, commit $COMMIT, output $OUT"

if ((WITH_WHEELS)); then
  export ROOT PY PYTHONPATH
  STAGE_LABEL="install_wheels $SITE (benchmarks/gpu_wheels, --no-deps --target)" \
    run_stage install "$T_INSTALL" bash -c "$(declare -f install_wheels); install_wheels '$SITE'"
  # Whatever the install did, the later stages run (and report what they find).
  if [[ -d $SITE ]]; then export PYTHONPATH="$SITE:$PYTHONPATH"; fi
else
  echo "skipped (dry run: the current environment)" >"$WORK/install.status"
fi

INFO_PY="\"$PY\" benchmarks/gpu_check_table.py info --mode $MODE --commit \"$COMMIT\" --out \"$WORK/info.json\""
if [[ $MODE == gpu ]]; then
  STAGE_LABEL="nvidia-smi; gpu_check_table.py info" run_stage info "$T_INFO" \
    bash -c "nvidia-smi || true; $INFO_PY"
else
  STAGE_LABEL="gpu_check_table.py info" run_stage info "$T_INFO" bash -c "$INFO_PY"
fi

run_stage td3 "$T_TD3" "$PY" benchmarks/td3_cudagraph_check.py "${TD3_ARGS[@]}"


E2E_COMMON=(env=HalfCheetah-v5 "${E2E_ARGS[@]}" logger=csv
  "collector.total_frames=$E2E_FRAMES" "collector.init_random_frames=$E2E_INIT"
  "replay_buffer.size=$E2E_FRAMES" "logger.eval_iter=$E2E_FRAMES" logger.eval_episodes=1
  logger.video=false "checkpoint.interval=$((E2E_FRAMES * 10))" seed=0)
printf 'python examples/cdpp.py algo={cdpp,ddpg} %s\n' "${E2E_COMMON[*]}" >"$WORK/e2e.cmd"
for algo in cdpp ddpg; do
  limit_var="T_E2E_${algo^^}"
  run_stage "e2e_$algo" "${!limit_var}" "$PY" examples/cdpp.py "algo=$algo" "${E2E_COMMON[@]}" \
    "hydra.run.dir=$WORK/e2e_$algo"
  if [[ -f $WORK/e2e_$algo/metrics.csv ]]; then
    cp "$WORK/e2e_$algo/metrics.csv" "$OUT/e2e_${algo}_metrics.csv"
  fi
done

run_stage update "$T_UPDATE" "$PY" benchmarks/update_speed.py "${UPDATE_ARGS[@]}"

TOTAL=$(($(date +%s) - START))
"$PY" benchmarks/gpu_check_table.py report "$WORK" --out "$OUT/gpu_check.md" \
  --total-seconds "$TOTAL" --init-random-frames "$E2E_INIT" --skip-frames "$E2E_SKIP" >>"$LOG"
say "gpu_check.sh: report in $OUT/gpu_check.md after $TOTAL s"
cat "$OUT/gpu_check.md"

failed=0
for name in install info td3 update e2e_cdpp e2e_ddpg; do
  status=$(cat "$WORK/$name.status" 2>/dev/null || echo "not run")
  [[ $status == ok || $status == skipped\ \(dry* ]] || failed=1
done
if [[ ${GPU_CHECK_KEEP:-0} == 1 ]]; then echo "scratch kept: $WORK"; else rm -rf "$WORK"; fi
exit $failed
