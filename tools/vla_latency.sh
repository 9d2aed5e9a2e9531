#!/usr/bin/env bash
# The latency table (the paper's Table 6) on this machine: full-size random checkpoints
# (Qwen2.5-0.5B + SigLIP so400m + released M²Tok, built with transformers), converted to
# four weight mixes, timed in Rust per stage, beside the same loop in PyTorch (F32, BF16)
# in the same run → benches/results/vla_latency.md. About 15 minutes; ~12 GB of disk
# under LATENCY_DIR (default target/fullvla).
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh
dir=$(realpath -m "${LATENCY_DIR:-target/fullvla}")
steps=${STEPS:-5}
if [ ! -f "$dir/vla.json" ]; then
    (cd tools && ../.venv/bin/python -m vla.make_tiny "$dir" --full)
fi
conv() {
    name=$1; shift
    # An existing file is kept only while this runtime still reads it (verify).
    { [ -f "$dir/$name.gguf" ] && target/release/m2tok-model verify "$dir/$name.gguf" >/dev/null 2>&1; } ||
        target/release/m2tok-model convert --m2tok "$dir/m2tok.safetensors" \
        --lm "$dir/lm" --vision "$dir/vision" --projectors "$dir/projectors.safetensors" \
        --tokenizer "$dir/tokenizer.json" --out "$dir/$name.gguf" "$@" >/dev/null
}
conv f32 --type all=f32
conv bf16 --type all=bf16 --type m2tok=bf16
conv q8 --type all=bf16 --type m2tok=bf16 --type lm=q8_0 --type embed=q8_0
conv q4 --type all=bf16 --type m2tok=bf16 --type lm=q4_0 --type embed=q8_0
for dt in f32 bf16; do
    (cd tools && ../.venv/bin/python -m vla.latency_torch "$dir" --dtype $dt --steps 3 \
        --out "$dir/torch_$dt.json") 2>/dev/null
done
fast=$(.venv/bin/python -c "import json; r={x['name']: x for x in json.load(open('benches/results/recon.json'))['rows']}; print(r['fast']['tokens_per_chunk'])" 2>/dev/null || echo 69.2)
target/release/vla_latency --steps "$steps" \
    --model f32="$dir/f32.gguf" --model bf16="$dir/bf16.gguf" --model q8_0="$dir/q8.gguf" --model q4_0="$dir/q4.gguf" \
    --no-amx-row bf16 --int8-row q8_0 --int8-row q4_0 --baselines-on q4_0 --fast-len "$fast" \
    --torch f32="$dir/torch_f32.json" --torch bf16="$dir/torch_bf16.json" \
    --out benches/results/vla_latency.md
# The README's bar chart of the table, beside the paper's GPU figures.
.venv/bin/python tools/plots.py latency benches/results/vla_latency.md benches/results/vla_latency.png
