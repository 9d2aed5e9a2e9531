#!/usr/bin/env bash
# Speculative-decoding acceptance of a trained policy, offline at several chunk delays
# (issue 14): the policy drives the simulator synchronously through m2tokd with every
# control tick's observation recorded (closed_loop.py --sync --record-ticks); for each
# delay D in DELAYS [1 2 4 8 25] ticks, vla.replay_dir keeps the observations a robot
# whose chunks arrive D ticks after their observation would have sent (ticks 0, D, 2D, …)
# and `m2tok-policy replay --executed D` decodes them plainly and with each drafter in
# DRAFTERS [previous motion motion-hold jacobi], checks every answer is identical and
# prints passes per step and acceptance. A delay of 0 does not exist for a robot (the next
# observation cannot be captured before the last chunk arrives): 1 tick is the fastest.
#
# NO_FALLBACK=1 drafts every step (a drafter's own acceptance; the default lets drafts that
# do not pay switch themselves off, as m2tokd does).
#
# usage: tools/spec_acceptance.sh MODEL.gguf MODEL_DIR OUT_DIR [--episodes 1] [--seed 1000]
#        (MODEL_DIR: the vla.train export the file was converted from, for its tokenizer)
set -euo pipefail
cd "$(dirname "$0")/.."
model=$1 model_dir=$(realpath "$2") out=$(realpath -m "$3")
shift 3
episodes=1 seed=1000
while [ $# -gt 0 ]; do
    case $1 in
        --episodes) episodes=$2; shift 2 ;;
        --seed) seed=$2; shift 2 ;;
        *) echo "spec_acceptance: unknown argument $1" >&2; exit 2 ;;
    esac
done
mkdir -p "$out"
if [ ! -f "$out/ticks.npz" ]; then
    tools/serve_closed_loop.sh "$model" "$out/m2tokd.log" --episodes "$episodes" --seed "$seed" --steps 400 \
        --sync --record "$out/ticks.npz" --record-ticks --instruction "transfer the cube to the other arm" \
        --json "$out/closed_loop.json" 2> >(grep -v GLFW >&2) | grep -e '^episode' -e '^recorded'
fi
for d in ${DELAYS:-1 2 4 8 25}; do
    (cd tools && ../.venv/bin/python -m vla.replay_dir "$out/ticks.npz" "$out/delay-$d" --delay "$d" \
        --tokenizer "$model_dir/tokenizer.json") >/dev/null
    for drafter in ${DRAFTERS:-previous motion motion-hold jacobi}; do
        echo "== delay $d ticks, drafter $drafter"
        target/release/m2tok-policy replay "$model" "$out/delay-$d" --drafter "$drafter" --executed "$d" \
            --max-draft "${MAX_DRAFT:-16}" ${NO_FALLBACK:+--no-fallback} --threads 1 | tail -n 2
    done
done
