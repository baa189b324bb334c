#!/usr/bin/env bash
# Pack a slot's results for the trip back (at most 8 files come back from a device command):
#
#   bash experiments/gpu_pack.sh RES OUT
#
# OUT/res.tgz holds RES; OUT/slot.log its log (readable at once); OUT/jax_cache.tgz the
# compilation cache when it fits in 15 MB (carry it unpacked into the next call as .jax_cache_gpu).
set -u
res=${1:?usage: gpu_pack.sh RES OUT}; out=${2:?usage: gpu_pack.sh RES OUT}
mkdir -p "$out"
cp "$res/slot.log" "$out/" 2>/dev/null
tar czf "$out/res.tgz" "$res" 2>/dev/null
cache=${JAX_CACHE:-$PWD/.jax_cache_gpu}
if [ -d "$cache" ]; then
  tar czf /tmp/jax_cache.tgz -C "$(dirname "$cache")" "$(basename "$cache")"
  size=$(stat -c %s /tmp/jax_cache.tgz)
  if [ "$size" -lt 15000000 ]; then cp /tmp/jax_cache.tgz "$out/"; else echo "cache $size bytes: too large to bring back"; fi
fi
ls -la "$out"
