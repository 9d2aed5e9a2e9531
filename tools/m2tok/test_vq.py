#!/usr/bin/env python3
"""The learned baselines and the ablations train and round-trip: VQ-BET- and VQ-VLA-style
RVQ tokenizers and the shared-codebook / single-head M²Tok each lower their loss over a
short run on smooth synthetic chunks, their ids stay inside their codebooks, and the
shared-codebook export converts and encodes in Rust exactly as in PyTorch.

usage: python -m m2tok.test_vq BIN_DIR WORKDIR
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from m2tok.train import load_trained


def train(work, name, extra, data):
    out = work / name
    subprocess.run([sys.executable, "-m", "m2tok.train", "--data", str(data), "--out", str(out), "--batch", "64",
                    "--steps", "40", "--lr", "1e-3", "--threads", "1", "--log-every", "10"] + extra,
                   check=True, stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    log = [json.loads(line) for line in open(out / "log.jsonl")]
    return out, log


def main():
    bin_dir, work = Path(sys.argv[1]), Path(sys.argv[2])
    work.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    steps = rng.normal(0, 0.05, size=(600, 8, 14)).astype(np.float32)
    chunks = np.cumsum(steps, axis=1) + rng.uniform(-1, 1, size=(600, 1, 14)).astype(np.float32)
    data = work / "chunks.npy"
    np.save(data, chunks.astype(np.float32))
    tiny = {"hidden": 32, "quant_dims": [32, 64, 64], "post_quant_dims": [64, 64, 32], "codes": 16}
    cases = {
        "vqbet": ["--model", "vqbet"],
        "vqvla": ["--model", "vqvla"],
        "shared": ["--config", json.dumps({**tiny, "shared_codebook": True}), "--codebook-restart", "5"],
        "single_head": ["--config", json.dumps({**tiny, "quant_heads": 1})],
    }
    passed = 0
    for name, extra in cases.items():
        out, log = train(work, name, extra, data)
        first = np.mean([e["recon"] for e in log[:5]])
        last = np.mean([e["recon"] for e in log[-5:]])
        assert last < first, f"{name}: reconstruction loss did not fall ({first:.5f} → {last:.5f})"
        model, meta = load_trained(out)
        c = model.config
        x = torch.from_numpy((chunks[:32, :, :7] - chunks[:32, :1, :7]).copy())
        ids = model.encode(x)
        groups = c.quant_heads if meta["model"] == "m2tok" else c.rvq_layers
        local = ids.reshape(len(x), -1, groups) - torch.arange(groups) * c.codes
        assert local.min() >= 0 and local.max() < c.codes, f"{name}: ids outside their codebooks"
        rec = model.decode(ids)
        assert rec.shape == x.shape and torch.isfinite(rec).all()
        print(f"{name}: recon {first:.5f} → {last:.5f}, {ids.shape[1]} tokens per arm-chunk")
        passed += 1

    # The shared-codebook export has one codebook per head again and runs in Rust.
    model, _ = load_trained(work / "shared")
    gguf = work / "shared.gguf"
    subprocess.run([str(bin_dir / "m2tok-model"), "convert", "--m2tok", str(work / "shared" / "m2tok.safetensors"),
                    "--out", str(gguf), "--type", "all=f32"], check=True, stdout=subprocess.DEVNULL)
    np.save(work / "val.npy", chunks[:64])
    subprocess.run([str(bin_dir / "m2tok-tokenize"), "encode", str(gguf), str(work / "val.npy"),
                    str(work / "ids.npy")], check=True, stderr=subprocess.DEVNULL)
    rust = np.load(work / "ids.npy").astype(np.int64)
    x = torch.from_numpy(chunks[:64])
    ref = torch.cat([model.encode(x[..., :7] - x[:, :1, :7]), model.encode(x[..., 7:] - x[:, :1, 7:])], 1).numpy()
    agree = (rust == ref).mean()
    # A mismatch is only acceptable as a tie: both codes equally similar to the latent
    # (restarts can seed two codes from the same slice).
    c = model.config
    with torch.no_grad():
        lat = torch.cat([model.latent(x[..., :7] - x[:, :1, :7]), model.latent(x[..., 7:] - x[:, :1, 7:])], 1)
        f = torch.nn.functional.normalize(lat.view(64, -1, c.quant_heads, c.code_dim), dim=-1)
        sims = torch.einsum("brhd,hnd->brhn", f, model.quantizer.normalized_codes()).reshape(64, -1, c.codes)
    local = lambda ids: torch.from_numpy(ids.reshape(64, -1) % c.codes)
    gap = (sims.gather(-1, local(ref)[..., None]) - sims.gather(-1, local(rust)[..., None])).abs().max().item()
    assert agree == 1.0 or gap < 1e-5, f"shared codebook: {100 * agree:.2f} % agreement, cosine gap {gap:.2e}"
    print(f"shared codebook: Rust encode vs PyTorch on 64 chunks: {100 * agree:.2f} % equal, "
          f"largest cosine gap between the two choices {gap:.1e} (ties only)")
    passed += 1
    print(f"test_vq: {passed} passed, 0 failed")


if __name__ == "__main__":
    main()
