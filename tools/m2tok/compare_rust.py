#!/usr/bin/env python3
"""The Rust M²Tok against this PyTorch reference on the same weights.

Builds an M²Tok with random weights (seeded), exports and converts it (F32), encodes the
same random bimanual chunks with both and decodes the same ids with both; prints the
token agreement and the decoded actions' max relative error, and fails past the limits.

usage: compare_rust.py BIN_DIR WORKDIR [--released] [--chunks N] [--seed S]
"""
import argparse
import subprocess
from pathlib import Path

import numpy as np
import torch

from m2tok.export import export
from m2tok.model import M2Tok, M2TokConfig, to_deltas

TINY = dict(hidden=32, quant_dims=[32, 64, 64], post_quant_dims=[64, 64, 32], codes=16)


def run(*args):
    return subprocess.run([str(a) for a in args], check=True, capture_output=True, text=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("bin_dir", type=Path)
    ap.add_argument("work", type=Path)
    ap.add_argument("--released", action="store_true", help="the released widths (159 M parameters)")
    ap.add_argument("--chunks", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(a.seed)
    cfg = M2TokConfig() if a.released else M2TokConfig(**TINY)
    model = M2Tok(cfg).eval()
    st, gguf = a.work / "m2tok.safetensors", a.work / "m2tok.gguf"
    export(model.state_dict(), st)
    run(a.bin_dir / "m2tok-model", "convert", "--m2tok", st, "--out", gguf, "--type", "all=f32",
        "--chunk-len", cfg.chunk_len, "--m2tok-heads", cfg.attn_heads)

    # Smooth random trajectories: cumulative sums of small steps, like joint motion.
    rng = np.random.default_rng(a.seed)
    steps = rng.normal(0, 0.05, size=(a.chunks, cfg.chunk_len, 2 * cfg.action_dim)).astype(np.float32)
    chunks = (np.cumsum(steps, axis=1) + rng.uniform(-1, 1, size=(a.chunks, 1, 2 * cfg.action_dim))).astype(np.float32)
    np.save(a.work / "chunks.npy", chunks)
    run(a.bin_dir / "m2tok-tokenize", "encode", gguf, a.work / "chunks.npy", a.work / "ids.npy")
    ids_rust = np.load(a.work / "ids.npy").astype(np.int64)

    x = torch.from_numpy(chunks)
    arms = [to_deltas(x[..., arm * cfg.action_dim:(arm + 1) * cfg.action_dim]) for arm in range(2)]
    with torch.no_grad():
        ids_ref = torch.cat([model.encode(d) for d in arms], dim=1).numpy()
        # Margin of each choice: best minus second-best cosine, to explain any mismatch.
        lat = torch.cat([model.latent(d) for d in arms], dim=1)
        b, r2, _ = lat.shape
        f = torch.nn.functional.normalize(lat.view(b, r2, cfg.quant_heads, cfg.code_dim), dim=-1)
        sims = torch.einsum("brhd,hnd->brhn", f, model.quantizer.normalized_codes())
        top2 = sims.topk(2, dim=-1).values
        margin = (top2[..., 0] - top2[..., 1]).reshape(b, -1).numpy()
    agree = ids_rust == ids_ref
    print(f"token agreement: {agree.mean() * 100:.3f}% of {agree.size} tokens "
          f"({'released' if a.released else 'tiny'} config, {a.chunks} chunks)")
    if not agree.all():
        print(f"mismatches: {(~agree).sum()}, their cosine margins: {np.sort(margin[~agree])[:10]} "
              f"(median margin overall {np.median(margin):.2e})")

    np.save(a.work / "ids_ref.npy", ids_ref.astype(np.uint32))
    run(a.bin_dir / "m2tok-tokenize", "decode", gguf, a.work / "ids_ref.npy", a.work / "dec.npy")
    dec_rust = np.load(a.work / "dec.npy")
    n = model.config.latent_steps * model.config.quant_heads
    with torch.no_grad():
        dec_ref = torch.cat([model.decode(torch.from_numpy(ids_ref[:, arm * n:(arm + 1) * n])) for arm in range(2)],
                            dim=2).numpy()
    rel = np.abs(dec_rust - dec_ref).max() / max(np.abs(dec_ref).max(), 1e-12)
    print(f"decoded actions: max relative error {rel:.2e} (limit 1e-4)")
    ok = rel <= 1e-4 and (agree.all() or np.all(margin[~agree] < 1e-5))
    print(f"compare_rust: {int(ok)} passed, {int(not ok)} failed")
    raise SystemExit(0 if ok else 1)


if __name__ == "__main__":
    main()
