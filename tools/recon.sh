#!/usr/bin/env bash
# The reconstruction table (the paper's Table 1 on our data), end to end:
#   1. scripted ALOHA demonstrations in MuJoCo (tools/sim/aloha_demos.py): 100 TransferCube
#      and 40 Insertion seeds, successful episodes kept;
#   2. k = 8 chunks with an episode-level train/validation split (m2tok.data);
#   3. every learned tokenizer trained on the same split, batches and step budget
#      (m2tok.recon_table train; skips rows already trained);
#   4. evaluation on the held-out split, Rust decode latency, loss curves
#      → benches/results/recon.md (+ .json, recon_loss.png).
# About 1.5 hours of background work on a 2-vCPU machine. RECON_DIR (default target/recon)
# holds the data and the runs.
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh --sim
dir=$(realpath -m "${RECON_DIR:-target/recon}")
mkdir -p "$dir"
if [ ! -f "$dir/aloha/transfer_cube_summary.json" ]; then
    MUJOCO_GL=egl .venv-sim/bin/python tools/sim/aloha_demos.py "$dir/aloha" --task transfer_cube --episodes 100 --seed 0
fi
if [ ! -f "$dir/aloha/insertion_summary.json" ]; then
    MUJOCO_GL=egl .venv-sim/bin/python tools/sim/aloha_demos.py "$dir/aloha" --task insertion --episodes 40 --seed 1000
fi
if [ ! -f "$dir/chunks/train.npy" ]; then
    (cd tools && ../.venv/bin/python -m m2tok.data "$dir/chunks" "$dir"/aloha/*.hdf5)
fi
(cd tools && ../.venv/bin/python -m m2tok.recon_table train --data "$dir/chunks" --runs "$dir/runs" --quiet)
(cd tools && ../.venv/bin/python -m m2tok.recon_table table --data "$dir/chunks" --runs "$dir/runs" \
    --out ../benches/results/recon.md --rust-bin ../target/release)
