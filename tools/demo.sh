#!/usr/bin/env bash
# The main job on the built-in default: the policy daemon and a simulated robot (gym-aloha's
# MuJoCo TransferCube scene) in closed loop over shared memory, in real time at 50 Hz.
# The model is the trained TransferCube policy where one ships (models/transfer_cube.gguf,
# written by tools/train_policy.sh; its success rate is measured on held-out seeds from
# 1000), or else the demo model: tiny random checkpoints in the released layouts,
# converted with mixed weight types, which proves the plumbing (frames in, chunks out,
# timing, no drops) but never solves the task. DEMO_MODEL=path serves another file.
# The robot plays a model's chunks as serve_closed_loop.sh's PLAYBACK says (default auto:
# temporal ensembling for absolute joint-target policies, the newest chunk otherwise), and
# sends its next observation on the tick its answer lands (closed_loop.py --send after-poll).
# Prints the success rate, per-stage latency (median, p99), IPC latency, missed deadlines
# and the daemon's control-tick lateness; writes the first episode as an mp4 and a PNG of
# latency, chunk delay and lateness (target/demo/closed_loop.{mp4,png}).
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh --demo

demo=target/demo
bin=target/release
mkdir -p "$demo"
model=${DEMO_MODEL:-models/transfer_cube.gguf}
if [ -f "$model" ]; then
    episodes=${DEMO_EPISODES:-3} steps=400 seed=1000
else
    model=$demo/demo-vla.gguf episodes=${DEMO_EPISODES:-2} steps=250 seed=0
    $bin/m2tok-model fixtures "$demo" 1 >/dev/null
    $bin/m2tok-model convert --m2tok "$demo/m2tok.safetensors" --lm "$demo/lm" --vision "$demo/vision" \
        --projectors "$demo/projectors.safetensors" --tokenizer "$demo/tokenizer.json" \
        --out "$model" --type lm=q8_0 --type vision=bf16
fi
$bin/m2tok-model verify "$model"

tools/serve_closed_loop.sh "$model" "$demo/m2tokd.log" --episodes "$episodes" --steps "$steps" --seed "$seed" \
    --instruction "transfer the cube to the other arm" --json "$demo/closed_loop.json" --video "$demo/closed_loop.mp4"
grep -e "ready in" -e "control ticks" "$demo/m2tokd.log"
echo "model: $model"
.venv-sim/bin/python tools/plots.py closed_loop "$demo/closed_loop.png" "$demo/closed_loop.json" "$demo/m2tokd.log"
