#!/usr/bin/env bash
# Installs what the project needs on a fresh machine: Rust components, the aarch64
# target (the NEON path must compile), and the Python venv with tools/requirements.txt.
# Idempotent. `--no-build` skips the release build.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v cargo >/dev/null 2>&1; then
    echo "setup: no cargo on PATH; install a Rust toolchain with rustup first" >&2
    exit 1
fi
if command -v rustup >/dev/null 2>&1; then
    rustup component add rustfmt clippy >/dev/null 2>&1 || true
    rustup target list --installed | grep -q aarch64-unknown-linux-gnu \
        || rustup target add aarch64-unknown-linux-gnu
fi

if [ ! -x .venv/bin/python ] || ! .venv/bin/python -c 'import gguf, numpy, safetensors' 2>/dev/null; then
    if ! python3 -m venv .venv 2>/dev/null; then
        apt-get update -qq && apt-get install -y -qq python3-venv
        python3 -m venv .venv
    fi
    .venv/bin/pip install -q --disable-pip-version-check -r tools/requirements.txt
fi

if [ "${1:-}" != "--no-build" ]; then
    cargo build --release --workspace
fi
