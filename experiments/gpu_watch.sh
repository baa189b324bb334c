#!/usr/bin/env bash
# Watch a detached GPU slot for SECONDS, packing its results into OUT every 20 s (so a command cut
# short by its time limit still brings back the newest partial record), then pack them once more:
#
#   bash experiments/gpu_watch.sh NAME SECONDS RES OUT [-- COMMAND...]   (COMMAND: start it first)
#
# OUT gets slot.log and res.tgz (all of RES) only: a device command brings back at most 8 files.
set -u
name=$1; seconds=$2; res=$3; out=$4; shift 4
mkdir -p "$res" "$out"
snapshot() {
  cp "$res/slot.log" "$out/" 2>/dev/null
  tar czf "$out/.res.tgz.part" "$res" 2>/dev/null && mv "$out/.res.tgz.part" "$out/res.tgz"
}
( while sleep 20; do snapshot; done ) & copier=$!
bash .whl/detach.sh "$name" "$seconds" "$@"; status=$?
kill $copier 2>/dev/null; wait $copier 2>/dev/null
rm -f "$out/.res.tgz.part"
bash "$(dirname "$0")/gpu_pack.sh" "$res" "$out" > /dev/null
exit $status
