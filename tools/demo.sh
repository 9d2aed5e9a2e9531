#!/usr/bin/env bash
# The main job on the built-in default, until the daemon exists: build, make the demo
# model (tiny random checkpoints in the released layouts), convert it with mixed
# weight types, verify and list it, run policy steps on it, then print the kernel benchmark table on the real
# model shapes (also written to target/kernels.md).
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh

demo=target/demo
bin=target/release/m2tok-model
$bin fixtures "$demo" 1
$bin convert --m2tok "$demo/m2tok.safetensors" --lm "$demo/lm" --vision "$demo/vision" \
    --projectors "$demo/projectors.safetensors" --tokenizer "$demo/tokenizer.json" \
    --out "$demo/demo-vla.gguf" --type lm=q8_0 --type vision=bf16
$bin verify "$demo/demo-vla.gguf"
$bin inspect "$demo/demo-vla.gguf" > "$demo/inspect.txt"
head -n 12 "$demo/inspect.txt"
# The policy step on the demo model: a 640×480 frame, 14 joints and an instruction in,
# an 8 × 14 chunk out; per-stage median and p99 over 20 steps.
target/release/m2tok-policy bench "$demo/demo-vla.gguf" --steps 20
target/release/kernels --out target/kernels.md
