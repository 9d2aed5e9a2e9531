#!/usr/bin/env bash
# The project's test command (README, .ci/run). Set M2TOK_EXPECT (e.g. avx2,avx512,vnni,bf16,amx)
# to make every fast path that is not usable a failure instead of a skip; .ci/run sets it
# from the CPU's own flags. Formatting, lints, the kernel tests on
# AArch64 under qemu (NEON path), every Rust test, GGUF conformance against gguf-py, and a quick run of
# the kernel bench (it verifies each kernel against its scalar twin before timing), and
# the Rust M²Tok and the Rust VLA policy against their PyTorch references.
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh --no-build

mkdir -p target/test-logs
# One step of Python checks: stdout to the console and target/test-python.log, stderr
# (library warnings) to target/test-logs/NAME.stderr, printed with the step's name when
# the step fails. Runs in tools/.
pystep() {
    local name=$1
    shift
    if ! env -C tools ../.venv/bin/python -m "$@" 2>"target/test-logs/$name.stderr" | tee -a target/test-python.log; then
        echo "test step '$name' failed (python -m $*); its stderr:" >&2
        tail -n 60 "target/test-logs/$name.stderr" >&2
        exit 1
    fi
}

cargo fmt --all -- --check
cargo clippy --workspace --all-targets -- -D warnings
# The kernels' property tests again on AArch64 (NEON path) under qemu, whose default CPU
# has NEON, the dot product and i8mm whatever this machine's M2TOK_EXPECT says.
M2TOK_EXPECT=neon,i8mm CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc \
CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L /usr/aarch64-linux-gnu" \
    cargo test -p m2tok-kernels --target aarch64-unknown-linux-gnu 2>&1 | tee target/test-aarch64.log
cargo test --workspace 2>&1 | tee target/test-rust.log
cargo build -q --release -p m2tok-weights -p m2tok-runtime -p m2tok-client
# The policy that ships (tools/demo.sh's default) must stay readable by this runtime.
if [ -f models/transfer_cube.gguf ]; then
    target/release/m2tok-model verify models/transfer_cube.gguf
fi
.venv/bin/python tools/check_gguf.py target/release/m2tok-model target/check_gguf | tee target/test-python.log
# The Rust M²Tok against the PyTorch reference on the same weights (tiny and released widths).
pystep m2tok-compare-tiny m2tok.compare_rust ../target/release ../target/compare_tiny
pystep m2tok-compare-released m2tok.compare_rust ../target/release ../target/compare_released --released --chunks 64
# The trainer: two DDP processes (gloo) follow the one-process loss curve.
pystep m2tok-ddp m2tok.test_ddp ../target/test_ddp
pystep m2tok-data m2tok.test_data ../target/test_data
pystep m2tok-baselines m2tok.test_baselines
pystep m2tok-vq m2tok.test_vq ../target/release ../target/test_vq
# The Rust text tokenizer against transformers' on Qwen's tokenizer.json.
pystep text-tokenizer vla.test_text_tokenizer ../target/release
# The daemon with the Python client: layouts, chunks equal to the policy's, bad input, a dead client.
pystep client client.test_client ../target/release ../target/test_client
pystep sim-commands sim.test_commands
# Closed-loop outcomes binned by the objects' start pose (where in the scene a policy fails).
pystep sim-outcome-by-pose sim.test_outcome_by_pose
# The robot-side chunk players (switch, temporal ensembling) the simulator plays chunks with.
pystep chunk-players client.test_chunk_player
# Which player the simulated robot uses for a served model (PLAYBACK in serve_closed_loop.sh).
pystep sim-playback sim.test_playback ../target/release ../target/test_playback
# The scripted Insertion demonstrations end on the pin (in the simulator's venv).
if ! MUJOCO_GL=egl .venv-sim/bin/python tools/sim/test_insertion.py 2>target/test-logs/sim-insertion.stderr \
    | tee -a target/test-python.log; then
    echo "test step 'sim-insertion' failed; its stderr:" >&2
    tail -n 60 target/test-logs/sim-insertion.stderr >&2
    exit 1
fi
# The closed loop's task scenes and its fixed chunk delay, through m2tokd serving the shipped policy.
if [ -f models/transfer_cube.gguf ] && ! MUJOCO_GL=egl .venv-sim/bin/python tools/sim/test_closed_loop.py \
    models/transfer_cube.gguf target/test_closed_loop 2>target/test-logs/sim-closed-loop.stderr | tee -a target/test-python.log; then
    echo "test step 'sim-closed-loop' failed; its stderr:" >&2
    tail -n 60 target/test-logs/sim-closed-loop.stderr >&2
    exit 1
fi
# LeRobot datasets: lerobot's own writer (.venv-lerobot), our reader, both trainers on them.
pystep lerobot vla.test_lerobot ../target/test_lerobot
# The VLA trainer: bad episodes refused, the loss falls, two DDP processes follow one, and
# the exported model, converted, gives the Rust policy the reference's tokens.
pystep vla-train vla.test_train ../target/test_vla_train
# A model file back to the trainer's checkpoint directory (round trip, reference tokens, refusals).
pystep vla-from-gguf vla.test_from_gguf ../target/release ../target/test_from_gguf
# The PyTorch policy worker the simulator drives, and Rust/PyTorch agreement on recorded observations.
pystep vla-policy-pipe vla.test_policy_pipe ../target/release ../target/test_policy_pipe
# The Rust policy against transformers' Qwen2 + SigLIP (tiny random weights), stage by stage.
pystep vla-compare vla.compare_rust --bin ../target/release --obs 8 --out ../target/vla_compare.md
# The README's charts render from the bench results and the daemon's exit lines.
pystep plots test_plots ../target/test_plots
# Every kernel row against its scalar twin once (fails on an error over its bound).
cargo run -q --release -p m2tok-benches --bin kernels -- --verify > target/bench-verify.md
echo "bench verification: $(grep -c '^| ' target/bench-verify.md) table lines, every row within its bound"

# One closing line for everything that ran (each step above stops the script on failure).
sum_passed() { grep -hoE '(ok\. )?[0-9]+ passed' "$@" | grep -oE '[0-9]+' | awk '{s += $1} END {print s + 0}'; }
total=$(( $(sum_passed target/test-rust.log target/test-aarch64.log) + $(sum_passed target/test-python.log) ))
echo "tests: ${total} passed, 0 failed"
