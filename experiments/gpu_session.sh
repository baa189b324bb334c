#!/usr/bin/env bash
# The whole GPU measurement plan in one script, in priority order (docs/BENCHMARKS.md). Its steps'
# time limits add up to about 30 minutes (it has not run on a GPU yet); where commands are
# time-limited, start it detached (setsid/nohup) and watch RESULTS_DIR:
#
#   bash experiments/gpu_session.sh RESULTS_DIR [BEFORE_DIR]
#
# 1. experiments/gpu_benchmarks.sh (update before/after, bench_train configs, profile summary);
# 2. DrQ-v2 on the same card, steady frames/s (only where .drqv2/src holds a copy of
#    facebookresearch/drqv2 with its dependencies installed: a measuring tool, not part of the project);
# 3. walker_walk 100k frames, full CIBC, RUN_SEEDS (3) seeds x 20 envs, bf16: the first results record, with
#    run_summary and curve.png. 20 envs per seed is not the protocol's default (1): the record's
#    setting says so, and 20 envs may be called equivalent only once the same run at the default
#    has been recorded beside it (results_table keeps the two settings apart).
# Everything lands in RESULTS_DIR as soon as it exists.
set -u
res=${1:?usage: gpu_session.sh RESULTS_DIR [BEFORE_DIR]}; before=${2:-}
mkdir -p "$res"
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache PYTHONUNBUFFERED=1
stamp() { echo "== $(date -u +%T) $*"; }
stamp "session start"; nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
if [ "${SKIP_BENCH:-0}" != 1 ]; then
  stamp "gpu_benchmarks"
  VARIANTS=${VARIANTS:-full} CONFIGS=${CONFIGS:-1x20 3x20 3x20:vmap:patches 1x50} TRAIN_SECONDS=${TRAIN_SECONDS:-300} \
    bash experiments/gpu_benchmarks.sh "$res/bench" $before > "$res/bench.log" 2>&1
fi
if [ -d .drqv2/src ] && [ "${SKIP_DRQ:-0}" != 1 ]; then
  stamp "DrQ-v2 walker_walk ${DRQ_FRAMES:-20000} frames"
  ( cd .drqv2/src && MUJOCO_GL=egl PYOPENGL_PLATFORM=egl timeout ${DRQ_SECONDS:-240} python3 train.py \
      task@_global_=walker_walk num_train_frames=${DRQ_FRAMES:-20000} eval_every_frames=null save_video=false \
      save_train_video=false use_tb=false replay_buffer_num_workers=4 hydra.run.dir=exp_local/walker_walk \
      > "$res/drq_log.txt" 2>&1
    cp exp_local/walker_walk/train.csv "$res/drq_train.csv"
    python3 -c "import csv,json;r=list(csv.DictReader(open('$res/drq_train.csv')));f=[float(x['fps']) for x in r[1:]];print(json.dumps(dict(rows=len(r),steady_fps=sum(f)/max(1,len(f)))))" | tee "$res/drq_summary.json" )
fi
run=runs/walker_walk_100k_full
stamp "train $run"
timeout ${RUN_SECONDS:-900} python3 -m cibc_jax.train --task walker_walk --frames 100000 --seeds ${RUN_SEEDS:-3} --num-envs 20 \
  --bf16 --out $run --no-progress ${RUN_ARGS:-} > "$res/train.log" 2>&1
echo "train exit $?"
rec="$res/walker_walk/full_100k"; mkdir -p "$rec"
cp $run/config.json $run/metrics.jsonl "$rec/" 2>/dev/null
python3 experiments/run_summary.py $run --json "$rec/run_summary.json" > "$rec/run_summary.txt" 2>&1
python3 experiments/plot.py $run --title "walker_walk full CIBC 100k" --out "$rec/curve.png" >> "$rec/run_summary.txt" 2>&1
stamp "session done"
