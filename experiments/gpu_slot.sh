#!/usr/bin/env bash
# A GPU slot: the device measurements and runs, each result written to RES the moment it exists,
# so a slot that ends early still leaves everything before it.
#
#   bash experiments/gpu_slot.sh owed SECONDS RES [--dry-run]
#       the benchmarks of experiments/owed.toml (at most 5 minutes), then every owed entry that is
#       not done and fits the time left, in order (experiments/owed.py decides). RES mirrors the
#       repository: RES/results/TASK/NAME holds each run's record (config.json, metrics.jsonl
#       copied every 10 s, then run_summary.json and curve.png) and can be copied into results/
#       as it is; RES/bench the benchmarks' JSON and text; RES/logs each run's log; RES/slot.log
#       the slot's. --dry-run prints the plan and runs nothing. SLOT_COMMIT (the commit of the tree
#       sent) goes into each record's source.json.
#   STEPS="update train before stages drq" bash experiments/gpu_slot.sh RES
#       the named steps only, their files in RES.
#
# Start it detached (`.whl/detach.sh NAME SECONDS -- bash experiments/gpu_slot.sh RES`) and copy
# RES out at the end of every command (`experiments/gpu_pack.sh RES OUT`). Steps:
#   seeds    bench_seeds: ms per update of 1 and 5 seeds by seed loop and conv form, each profiled
#   conv     bench_conv: the encoder's convs alone, by layer and form
#   update   bench_update of this checkout: ms/update at B=512 bf16, SAC base and full CIBC, in each conv
#            layout (LAYOUTS, default "plain pad s2d"; networks.tensor_cores), profiled (auto) into
#            update_profile.txt
#   flags    bench_update of full CIBC (auto layout) under each XLA flag set of cibc_jax.xla_flags.CANDIDATES
#            (FLAG_SETS), one process each: XLA reads its flags once
#   train    a real walker_walk run (TRAIN_ARGS; default 1 seed x 20 envs, 40k frames, bf16; TRAIN_TREE:
#            the code of another tree, e.g. a git archive of an older commit),
#            then run_summary's breakdown and the curve (partial if the slot ends first)
#   before   bench_update of the checkout in .before (an older commit's cibc_jax), same card
#   stages   bench_train: compile apart from steady state, the per-stage breakdown, a profile
#   drq      DrQ-v2 (the authors' PyTorch code in .drqv2, not part of the project) on the card
#   env      bench_env for hopper and quadruped
# JAX's persistent compilation cache is JAX_CACHE (default .jax_cache_gpu): carry it to the next
# machine with the same jax, jaxlib and card and the programs load instead of compiling.
set -u
# The project's environment where there is one (`make setup`'s .venv); the GPU image's python3 else.
PY=python3
[ -x "$(dirname "$0")/../.venv/bin/python" ] && PY="$(cd "$(dirname "$0")/.." && pwd)/.venv/bin/python"
usage="usage: gpu_slot.sh owed SECONDS RES [--dry-run]  |  STEPS=... gpu_slot.sh RES"
mode=steps
if [ "${1:-}" = owed ]; then
  mode=owed; slot_seconds=${2:?$usage}; res=${3:?$usage}
  if [ "${4:-}" = --dry-run ]; then exec "$PY" "$(dirname "$0")/owed.py" plan "$slot_seconds" --owed "${OWED:-$(dirname "$0")/owed.toml}" --root . --root "$res"; fi
  deadline=$(( $(date +%s) + ${slot_seconds%.*} ))
else
  res=${1:?$usage}
fi
mkdir -p "$res"; res=$(cd "$res" && pwd)   # absolute: steps change directory
# PYTHONHASHSEED=0: needed for cache hits under jax 0.10 only (README, 'Compilation cache'); harmless under 0.11.
export PYTHONUNBUFFERED=1 PYTHONHASHSEED=0 JAX_COMPILATION_CACHE_DIR=${JAX_CACHE:-$PWD/.jax_cache_gpu}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0.5
here=$(cd "$(dirname "$0")" && pwd)
# --line-buffered: a step cut by the slot's end still leaves its lines in its .txt.
quiet() { grep --line-buffered -v -i "failed to import warp" || true; }
stamp() { echo "== $(date -u +%T) $*" | tee -a "$res/slot.log"; }
[ $mode = owed ] && STEPS="owed ${slot_seconds}s" || : "${STEPS:=update train before stages drq}"
stamp "slot start: $STEPS${SLOT_COMMIT:+ (commit $SLOT_COMMIT)}"
[ -n "${SLOT_COMMIT:-}" ] || stamp "warning: SLOT_COMMIT is not set: this slot's records name no commit, so the owed list counts them as other code"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader >> "$res/slot.log" 2>&1
"$PY" -c 'import jax, flax, optax, mujoco; print("jax", jax.__version__, jax.devices()[0].device_kind,
"flax", flax.__version__, "optax", optax.__version__, "mujoco", mujoco.__version__)' >> "$res/slot.log" 2>&1
ls "$JAX_COMPILATION_CACHE_DIR" 2>/dev/null | wc -l | sed 's/^/compilation cache entries at start: /' >> "$res/slot.log"

step_seeds() {
  # One seed alone first (the one-seed target), then the seed-batched candidates at 5 seeds.
  timeout ${SEEDS_SECONDS:-300} "$PY" "$here/bench_seeds.py" --seeds 5 --seed-counts 1 --forms map/xla \
    --no-sampler --profile /tmp/prof_seeds --out "$res/seeds_1.json" 2>&1 | quiet | tee "$res/seeds.txt"
  timeout ${SEEDS_SECONDS:-300} "$PY" "$here/bench_seeds.py" --seeds 5 --seed-counts 5 \
    --forms ${SEEDS_FORMS:-vmap/seedwise map/xla vmap/xla} --no-sampler --profile /tmp/prof_seeds \
    --out "$res/seeds_5.json" 2>&1 | quiet | tee -a "$res/seeds.txt"
  for d in /tmp/prof_seeds/*; do
    echo "== $(basename "$d")"; "$PY" "$here/profile_summary.py" "$d" --top 40
  done > "$res/seeds_profile.txt" 2>&1
}
step_conv() {
  timeout ${CONV_SECONDS:-150} "$PY" "$here/bench_conv.py" --out "$res/conv.json" 2>&1 | quiet | tee "$res/conv.txt"
}
step_update() {
  timeout ${UPDATE_SECONDS:-300} "$PY" "$here/bench_update.py" --batch 512 --dtypes bfloat16 \
    --variants baseline full --layouts ${LAYOUTS:-plain pad s2d} --out "$res/update_after.json" 2>&1 | quiet \
    | tee "$res/update_after.txt"
  timeout ${SEEDS_SECONDS:-150} "$PY" "$here/bench_seeds.py" --seeds 1 --seed-counts 1 --forms map/xla \
    --no-sampler --profile /tmp/prof_update --out "$res/update_seeds_1.json" 2>&1 | quiet | tee -a "$res/update_after.txt"
  for d in /tmp/prof_update/*; do
    echo "== $(basename "$d")"; "$PY" "$here/profile_summary.py" "$d" --top 40
  done > "$res/update_profile.txt" 2>&1
}
step_flags() {
  local names; names=${FLAG_SETS:-$("$PY" -c 'from cibc_jax.xla_flags import CANDIDATES; print(*CANDIDATES)')}
  for name in $names; do
    local flags; flags=$("$PY" -c "from cibc_jax.xla_flags import CANDIDATES; print(*CANDIDATES['$name'])")
    echo "== flags $name: $flags"
    XLA_FLAGS="${XLA_FLAGS:-} $flags" CIBC_XLA_DEFAULTS=0 timeout ${FLAG_SECONDS:-100} "$PY" "$here/bench_update.py" \
      --batch 512 --dtypes bfloat16 --variants full --out "$res/flags_$name.json" 2>&1 | quiet
  done | tee "$res/flags.txt"
}
step_before() {
  [ -d .before/cibc_jax ] || { echo "no .before/cibc_jax: skipped"; return; }
  PYTHONPATH="$PWD/.before:${PYTHONPATH:-}" timeout ${BEFORE_SECONDS:-150} "$PY" "$here/bench_update.py" \
    --batch 512 --dtypes bfloat16 --variants baseline full --out "$res/update_before.json" 2>&1 | quiet \
    | tee "$res/update_before.txt"
}
step_train() {
  local run=runs/slot_train
  rm -rf "$run"
  # Copies the run's rows to RES after every chunk, so a slot that ends early keeps a partial record.
  ( while sleep 10; do cp "$run/config.json" "$run/metrics.jsonl" "$res/" 2>/dev/null; done ) & local copier=$!
  # TRAIN_TREE: run another commit's code (a `git archive` of it, unpacked in an ignored folder).
  local tree; tree=$(cd "${TRAIN_TREE:-.}" && pwd); local run_abs=$PWD/$run
  ( cd "$tree" && PYTHONPATH="${SITE:-/tmp/site}:$tree" timeout ${TRAIN_SECONDS:-330} "$PY" -m cibc_jax.train \
      --task walker_walk --no-progress --out "$run_abs" \
      ${TRAIN_ARGS:---frames 40000 --num-envs 20 --bf16 --eval-every 10000} ) 2>&1 | quiet > "$res/train.log"
  echo "train exit ${PIPESTATUS[0]}" >> "$res/train.log"
  kill $copier 2>/dev/null
  cp "$run/config.json" "$run/metrics.jsonl" "$res/" 2>/dev/null
  "$PY" "$here/run_summary.py" "$run" --json "$res/run_summary.json" > "$res/run_summary.txt" 2>&1
  "$PY" "$here/plot.py" "$run" --out "$res/curve.png" >> "$res/run_summary.txt" 2>&1
  tail -n 4 "$res/train.log"; cat "$res/run_summary.txt"
}
step_stages() {
  timeout ${STAGES_SECONDS:-300} "$PY" "$here/bench_train.py" --bf16 --iterations 20 --mode time \
    --configs ${CONFIGS:-1x20} ${STAGES_ARGS:-} ${PROFILE---profile /tmp/cibc_profile} --out "$res/bench_train.json" 2>&1 | quiet \
    | tee "$res/bench_train.txt"
  [ -d /tmp/cibc_profile ] && "$PY" "$here/profile_summary.py" /tmp/cibc_profile --top 30 > "$res/profile.txt" 2>&1
}
step_drq() {
  [ -d .drqv2/src ] || { echo "no .drqv2: skipped"; return; }
  for f in .drqv2/gl/*.deb; do dpkg -x "$f" /; done; ldconfig
  local extra=; python3 -c 'import yaml,packaging,typing_extensions,cloudpickle' 2>/dev/null || extra='.drqv2/whl/fallback/*.whl'
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site_drq \
    .drqv2/whl/*.whl $extra
  ( cd .drqv2/src && PYTHONPATH=/tmp/site_drq:$PYTHONPATH MUJOCO_GL=egl PYOPENGL_PLATFORM=egl \
      timeout ${DRQ_SECONDS:-240} python3 train.py task@_global_=walker_walk num_train_frames=${DRQ_FRAMES:-30000} \
      eval_every_frames=null save_video=false save_train_video=false use_tb=false replay_buffer_num_workers=4 \
      hydra.run.dir=exp_local/walker_walk > "$res/drq_log.txt" 2>&1
    cp exp_local/walker_walk/train.csv "$res/drq_train.csv" )
  python3 -c "import csv,json;r=list(csv.DictReader(open('$res/drq_train.csv')));f=[float(x['fps']) for x in r[1:]];print(json.dumps(dict(rows=len(r),steady_fps=sum(f)/max(1,len(f)))))" \
    | tee "$res/drq_summary.json"
}
step_env() {
  timeout ${ENV_SECONDS:-200} "$PY" "$here/bench_env.py" --tasks hopper_hop quadruped_run --envs 1 16 256 1024 \
    --steps 10 --out "$res/bench_env.json" 2>&1 | quiet | tee "$res/bench_env.txt"
}

# One owed run: its record in RES/RECORD, copied while it runs; killed at the slot's deadline.
run_owed() {
  local name=$1 record=$2 kind=$3 command=$4 limit=$5
  local rec="$res/$record" log="$res/logs/$name.log" run=runs/$name
  mkdir -p "$rec" "$res/logs"; rm -rf "$run"
  "$PY" - "$rec/source.json" "$name" "$command" <<'PY'
import json, os, subprocess, sys, time
try:
    card = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                          capture_output=True, text=True).stdout.strip() or None
except OSError:
    card = None
json.dump(dict(entry=sys.argv[2], command=sys.argv[3], commit=os.environ.get("SLOT_COMMIT"), card=card,
               date=time.strftime("%Y-%m-%d", time.gmtime())), open(sys.argv[1], "w"), indent=1)
PY
  if [ "$kind" != run ]; then
    timeout "$limit" bash -c "$command" > "$log" 2>&1; echo "$name exit $?" >> "$log"; tail -n 3 "$log"; return
  fi
  ( while sleep 10; do cp "$run/config.json" "$run/metrics.jsonl" "$rec/" 2>/dev/null; done ) & local copier=$!
  timeout "$limit" bash -c "$command --out $run --no-progress" 2>&1 | quiet > "$log"
  echo "$name exit ${PIPESTATUS[0]}" >> "$log"
  kill $copier 2>/dev/null; wait $copier 2>/dev/null
  cp "$run/config.json" "$run/metrics.jsonl" "$rec/" 2>/dev/null
  "$PY" "$here/run_summary.py" "$run" --json "$rec/run_summary.json" > "$res/logs/$name.summary.txt" 2>&1
  "$PY" "$here/plot.py" "$run" --out "$rec/curve.png" >> "$res/logs/$name.summary.txt" 2>&1
  # The encoder's style-bias probe of the final checkpoint (checkpoints stay on the device; its JSON travels).
  timeout ${PROBE_SECONDS:-240} "$PY" -m cibc_jax.probe "$run" --out "$rec" > "$res/logs/$name.probe.txt" 2>&1
  tail -n 3 "$log"; cat "$res/logs/$name.summary.txt" "$res/logs/$name.probe.txt"
}

if [ $mode = steps ]; then
  for step in $STEPS; do
    stamp "$step"
    "step_$step" >> "$res/slot.log" 2>&1
  done
else
  slot_res=$res; owed=${OWED:-$here/owed.toml}; mkdir -p "$slot_res/bench"
  # The benchmarks of today's code first; each step's limit from owed.py (the seeds step runs twice).
  while IFS=$'\t' read -r step limit what; do
    stamp "bench $step (${limit}s): $what"
    case $step in
      seeds) SEEDS_SECONDS=$(( limit / 2 )) ;; stages) STAGES_SECONDS=$limit ;; conv) CONV_SECONDS=$limit ;;
      update) UPDATE_SECONDS=$limit ;; env) ENV_SECONDS=$limit ;;
    esac
    ( res=$slot_res/bench; CONFIGS=${CONFIGS:-5x20:vmap:seedwise 1x20} STAGES_ARGS=${STAGES_ARGS:---no-breakdown} \
      SEEDS_FORMS=${SEEDS_FORMS:-vmap/seedwise map/xla} PROFILE=${PROFILE-} "step_$step" ) >> "$slot_res/slot.log" 2>&1
  done < <("$PY" "$here/owed.py" bench "$slot_seconds" --owed "$owed")
  tried=()
  while :; do
    left=$(( deadline - $(date +%s) ))
    line=$("$PY" "$here/owed.py" next "$left" --owed "$owed" --root . --root "$slot_res" "${tried[@]/#/--skip=}") || break
    [ -n "$line" ] || { stamp "nothing owed fits the ${left}s left"; break; }
    IFS=$'\t' read -r name record kind command <<< "$line"
    tried+=("$name")
    # 20 s of the slot stay for packing the results; with less left than that, nothing more starts
    [ $(( left - 20 )) -ge 1 ] || { stamp "only ${left}s left: $name and the rest wait for the next slot"; break; }
    stamp "owed $name (${left}s left) -> $record"
    run_owed "$name" "$record" "$kind" "$command" $(( left - 20 )) >> "$slot_res/slot.log" 2>&1
  done
fi
stamp "slot done"
