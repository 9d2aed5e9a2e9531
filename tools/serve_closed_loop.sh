#!/usr/bin/env bash
# Serves MODEL.gguf with m2tokd (50 Hz, 640×480 frames, 2 threads) and drives the simulated
# robot against it with tools/sim/closed_loop.py ARGS...; the daemon's log goes to LOG, and
# the daemon is stopped however the closed loop ends. The robot starts once the daemon says
# it is ready; a daemon that exits before that fails this script at once with its log
# printed (not after the client's connect timeout).
#
# THREADS [2] sets the daemon's compute threads (1 where another process shares the core:
# spinning threads on an oversubscribed core slow a step several times).
# DRAFTER (default off) sets the daemon's speculative drafter (README's config table);
# DRAFT_FALLBACK=false drafts every step even where drafts do not pay (to measure them).
# PLAYBACK [auto] is how the robot plays the chunks in real time (tools/sim/playback.py):
# "auto" ensembles them (closed_loop.py --ensemble 0.01) for a model whose chunks are
# absolute joint targets (its GGUF's anchor "none") and plays the newest one otherwise;
# "switch" always plays the newest, "ensemble" always ensembles. --ensemble or --sync in
# the arguments win.
#
# usage: [DRAFTER=previous] [PLAYBACK=auto] tools/serve_closed_loop.sh MODEL.gguf LOG [closed_loop.py args...]
set -euo pipefail
cd "$(dirname "$0")/.."
model=$1 log=$2
shift 2
flags=$(.venv-sim/bin/python tools/sim/playback.py target/release "$model" "${PLAYBACK:-auto}" "$@")
playback=()
[ -n "$flags" ] && mapfile -t playback <<< "$flags"
prefix="m2tok-sim-$$"
config="${log%.log}.json"
cat > "$config" <<JSON
{"model": "$model", "prefix": "$prefix", "control_hz": 50, "frame_width": 640,
 "frame_height": 480, "threads": ${THREADS:-2}, "amx": true, "deadline_ms": 1000, "stale_ms": 1000, "overlap": "switch",
 "drafter": "${DRAFTER:-off}", "draft_fallback": ${DRAFT_FALLBACK:-true}}
JSON
# The ready line below is an info record: keep at least info for the daemon's target.
RUST_LOG="${RUST_LOG:-info}" target/release/m2tokd "$config" 2> "$log" &
daemon=$!
trap 'kill -INT $daemon 2>/dev/null || true; wait $daemon 2>/dev/null || true' EXIT
# Loading a model takes seconds (minutes for the full-size one on a cold page cache).
until grep -q "m2tokd: ready in" "$log" 2>/dev/null; do
    if ! kill -0 $daemon 2>/dev/null; then
        status=0
        wait $daemon || status=$?
        echo "serve_closed_loop: m2tokd exited with code $status before it was ready; its log ($log):" >&2
        cat "$log" >&2
        exit 1
    fi
    sleep 0.1
done
MUJOCO_GL=egl .venv-sim/bin/python tools/sim/closed_loop.py --prefix "$prefix" "${playback[@]}" "$@" \
    2> >(grep -v -e GLFW -e warnings.warn -e "config" >&2)
