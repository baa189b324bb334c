#!/usr/bin/env bash
# Watch a detached GPU slot for SECONDS, copying its results into OUT every 15 s (so a command cut
# short by its time limit still brings back the newest partial record), then pack them:
#
#   bash experiments/gpu_watch.sh NAME SECONDS RES OUT [-- COMMAND...]   (COMMAND: start it first)
set -u
name=$1; seconds=$2; res=$3; out=$4; shift 4
mkdir -p "$res" "$out"
( while sleep 15; do cp "$res"/*.json* "$res"/*.log "$res"/*.txt "$out"/ 2>/dev/null; done ) & copier=$!
bash .whl/detach.sh "$name" "$seconds" "$@"; status=$?
kill $copier 2>/dev/null
cp "$res"/*.json* "$res"/*.log "$res"/*.txt "$out"/ 2>/dev/null
bash "$(dirname "$0")/gpu_pack.sh" "$res" "$out" > /dev/null
exit $status
