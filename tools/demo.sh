#!/usr/bin/env bash
# The main job on the built-in default: the policy daemon on the demo model (tiny random
# checkpoints in the released layouts, converted with mixed weight types) and a simulated
# robot (gym-aloha's MuJoCo TransferCube scene) in closed loop over shared memory. Prints
# per-stage latency (median, p99), IPC latency, missed deadlines, and the daemon's
# control-tick lateness. With random weights the robot does not solve the task: this
# proves the plumbing (frames in, chunks out, timing, no drops).
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh --demo

demo=target/demo
bin=target/release
$bin/m2tok-model fixtures "$demo" 1 >/dev/null
$bin/m2tok-model convert --m2tok "$demo/m2tok.safetensors" --lm "$demo/lm" --vision "$demo/vision" \
    --projectors "$demo/projectors.safetensors" --tokenizer "$demo/tokenizer.json" \
    --out "$demo/demo-vla.gguf" --type lm=q8_0 --type vision=bf16
$bin/m2tok-model verify "$demo/demo-vla.gguf"

tools/serve_closed_loop.sh "$demo/demo-vla.gguf" "$demo/m2tokd.log" --episodes 2 --steps 250 \
    --json "$demo/closed_loop.json"
grep -e "ready in" -e "control ticks" "$demo/m2tokd.log"
