#!/usr/bin/env bash
# The device measurement plan for docs/BENCHMARKS.md, in priority order, each step time-boxed:
#
#   bash experiments/gpu_benchmarks.sh OUT_DIR [BEFORE_DIR]
#
# 1. the agent update (bench_update, baseline SAC and full CIBC at B=512 bf16); with BEFORE_DIR
#    (a copy of an older cibc_jax checkout) the same benchmark of that code first, on the same card;
# 2. the training program (bench_train): 1 seed x 20 and x 50 envs, 3 seeds (map, and vmap with
#    patch convs), with the stage breakdown and a profiler trace of the first config;
# 3. the trace's top kernels (profile_summary).
# Every step writes its JSON/text into OUT_DIR as soon as it has it.
set -u
out=${1:?usage: gpu_benchmarks.sh OUT_DIR [BEFORE_DIR]}; before=${2:-}
mkdir -p "$out"
here=$(cd "$(dirname "$0")" && pwd)
quiet() { grep -v -i "failed to import warp" || true; }
echo "== $(date -u +%T) $(python3 -c 'import jax; d=jax.devices()[0]; print(d.device_kind, jax.__version__)')"
if [ -n "$before" ]; then
  echo "== $(date -u +%T) bench_update (before: $before)"
  PYTHONPATH="$before:${PYTHONPATH:-}" timeout 150 python3 "$before/experiments/bench_update.py" --batch 512 \
    --dtypes bfloat16 --variants ${VARIANTS:-baseline full} --out "$out/update_before.json" 2>&1 | quiet
fi
[ "${SKIP_UPDATE:-0}" = 1 ] || { echo "== $(date -u +%T) bench_update"
timeout 150 python3 "$here/bench_update.py" --batch 512 --dtypes bfloat16 --variants ${VARIANTS:-baseline full} \
  --out "$out/update_after.json" 2>&1 | quiet; }
echo "== $(date -u +%T) bench_train"
timeout ${TRAIN_SECONDS:-330} python3 "$here/bench_train.py" --bf16 --iterations 20 --mode time \
  --configs ${CONFIGS:-1x20 1x50 3x20 3x20:vmap:patches} ${PROFILE---profile /tmp/cibc_profile} \
  ${BENCH_ARGS:-} --out "$out/bench_train.json" 2>&1 | quiet
if [ -d /tmp/cibc_profile ]; then
  python3 "$here/profile_summary.py" /tmp/cibc_profile --top 30 > "$out/profile.txt" 2>&1
  head -35 "$out/profile.txt"
fi
echo "== $(date -u +%T) done"
