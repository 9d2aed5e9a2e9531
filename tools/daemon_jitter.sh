#!/usr/bin/env bash
# The daemon's control-tick jitter at 50 Hz with both vCPUs loaded, normal scheduling vs.
# the real-time options (control thread SCHED_FIFO and pinned, policy threads at nice −10), and the IPC cost per message beside the policy step. For each mode:
# m2tokd on the demo model, a Python client driving it back to back (tools/client/drive.py),
# and one busy-loop process per CPU; the daemon prints the tick lateness at exit.
# usage: tools/daemon_jitter.sh [SECONDS per mode, default 205 (≥ 10 000 ticks at 50 Hz)]
# Writes benches/results/daemon_jitter.md.
set -euo pipefail
cd "$(dirname "$0")/.."
secs=${1:-205}
tools/setup.sh --no-build
cargo build -q --release -p m2tok-weights -p m2tok-runtime
bin=target/release
work=target/jitter
mkdir -p "$work"
if ! { [ -f "$work/demo-vla.gguf" ] && $bin/m2tok-model verify "$work/demo-vla.gguf" >/dev/null 2>&1; }; then
    $bin/m2tok-model fixtures "$work" 1 >/dev/null
    $bin/m2tok-model convert --m2tok "$work/m2tok.safetensors" --lm "$work/lm" --vision "$work/vision" \
        --projectors "$work/projectors.safetensors" --tokenizer "$work/tokenizer.json" \
        --out "$work/demo-vla.gguf" --type lm=q8_0 --type vision=bf16 >/dev/null
fi
out=benches/results/daemon_jitter.md
{
    echo "# Daemon control-tick jitter and IPC cost"
    echo
    echo "\`tools/daemon_jitter.sh $secs\` on $(nproc) vCPUs ($(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)), $(date -u +%F)."
    echo "Demo model (tiny, LM Q8_0, vision BF16, 640×480 frames), 50 Hz control, a Python client sending"
    echo "the next observation as soon as a chunk is back, and one busy-loop process per vCPU at normal priority."
    echo
    echo "| scheduling of the control thread | ticks | lateness p50 | p99 | max | messages | IPC in p50 / p99 | IPC out p50 / p99 | policy step p50 / p99 | chunk delay (actions, mean) | too late |"
    echo "|---|---|---|---|---|---|---|---|---|---|---|"
} > "$out"
for mode in normal rt; do
    prefix="m2tok-jitter-$$-$mode"
    rt=""
    [ "$mode" = rt ] && rt=', "control_cpu": 1, "control_priority": 80, "compute_nice": -10'
    cat > "$work/$mode.json" <<JSON
{"model": "$work/demo-vla.gguf", "prefix": "$prefix", "control_hz": 50, "frame_width": 640,
 "frame_height": 480, "threads": 2, "amx": true, "deadline_ms": 1000, "stale_ms": 1000$rt}
JSON
    $bin/m2tokd "$work/$mode.json" 2> "$work/$mode.log" &
    daemon=$!
    burners=()
    for _ in $(seq "$(nproc)"); do
        (while :; do :; done) &
        burners+=($!)
    done
    trap 'kill ${burners[*]} 2>/dev/null; kill -INT $daemon 2>/dev/null || true' EXIT
    drive=$(cd tools && ../.venv/bin/python -m client.drive "$prefix" "$secs" 2>/dev/null)
    kill "${burners[@]}" 2>/dev/null || true
    kill -INT $daemon
    wait $daemon || true
    trap - EXIT
    ticks=$(grep "control ticks" "$work/$mode.log")
    delay=$(grep "chunk delay" "$work/$mode.log")
    echo "$mode: $ticks"
    echo "$mode: $delay"
    echo "$mode: $drive"
    label="normal (SCHED_OTHER, not pinned)"
    [ "$mode" = rt ] && label="SCHED_FIFO 80 pinned to CPU 1; policy threads nice −10"
    python3 - "$label" "$ticks" "$drive" "$delay" >> "$out" <<'PY'
import json, re, sys
label, ticks, d, delay = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), sys.argv[4]
n, p50, p99, mx = re.search(r"(\d+) control ticks; lateness p50 (\d+) µs, p99 (\d+) µs, max (\d+) µs", ticks).groups()
mean, late = re.search(r"mean ([0-9.]+); .* too late (\d+)", delay).groups()
ms = lambda us: f"{int(us) / 1000:.2f} ms"
print(f"| {label} | {n} | {ms(p50)} | {ms(p99)} | {ms(mx)} | {d['messages']} | "
      f"{d['ipc_in_p50_us']:.0f} / {d['ipc_in_p99_us']:.0f} µs | {d['ipc_out_p50_us']:.0f} / {d['ipc_out_p99_us']:.0f} µs | "
      f"{d['step_p50_us'] / 1000:.1f} / {d['step_p99_us'] / 1000:.1f} ms | {mean} | {late} |")
PY
done
{
    echo
    echo "Lateness: how long after its absolute deadline (CLOCK_MONOTONIC) each tick woke, over"
    echo "the last 65 536 ticks. IPC in: the observation's capture stamp (set by the client just"
    echo "before publishing) to the daemon's receive; IPC out: the chunk's publish stamp to the"
    echo "client's wake-up on the chunk_ready event. Chunk delay: how many of a chunk's 8 actions"
    echo "were already in the past when the control loop took it (its observation's capture tick to"
    echo "the tick that took it); too late: all 8 were. Allocations in the loops: 0"
    echo "(\`tests/tests/daemon_no_alloc.rs\`)."
} >> "$out"
# The README's histograms of tick lateness and chunk delay, both modes.
.venv/bin/python tools/plots.py jitter benches/results/daemon_jitter.png \
    "normal=$work/normal.log" "SCHED_FIFO + nice -10=$work/rt.log"
cat "$out"
