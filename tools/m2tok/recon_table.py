#!/usr/bin/env python3
"""The reconstruction table (the paper's Table 1) on our data: every tokenizer trained on
the same training split with the same step budget, evaluated on the held-out split.

  python -m m2tok.recon_table train --data DIR --runs DIR [--rows a,b] [--steps S]
      trains the rows that need training (skips a row whose run finished)
  python -m m2tok.recon_table table --data DIR --runs DIR --out FILE.md [--rust-bin DIR]
      evaluates every row, times decoding (PyTorch; Rust for the M²Tok rows through
      `m2tok-model convert` and `m2tok-tokenize latency`), draws the loss curves as PNG
      next to FILE.md, prints the table and writes it to FILE.md (+ FILE.json)

DIR/{train,val}.npy are absolute bimanual chunks [N, 8, 14] from `m2tok.data`. Every
tokenizer sees one arm's in-chunk deltas; errors are measured on the deltas, which differ
from absolute targets only by the anchor a[0], so they are the absolute errors too.
"""
import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from m2tok.baselines import Binning, Fast
from m2tok.train import load_trained

NARROW = {"hidden": 128, "quant_dims": [128, 512, 512], "post_quant_dims": [512, 512, 128]}
BATCH = 256
STEPS = 1500
LR = 3e-4
RESTART = 20

# name → how it is built. "train" rows go through m2tok.train with these arguments.
ROWS = {
    "binning": {"label": "Binning (OpenVLA), 256 bins"},
    "fast": {"label": "FAST, normalised, scale 10, BPE 1024"},
    "vqbet": {"label": "VQ-BET-style RVQ (MLP, 2 × 256 codes)",
              "train": ["--model", "vqbet"]},
    "vqvla": {"label": "VQ-VLA-style causal conv RVQ (4 × 256 codes, dim 128)",
              "train": ["--model", "vqvla"]},
    "m2tok_narrow": {"label": "M²Tok narrow (512-wide), code restarts",
                     "train": ["--config", json.dumps(NARROW), "--codebook-restart", str(RESTART)], "m2tok": True},
    "m2tok_single_head": {"label": "ablation: single head (narrow, 1 × 256 codes of 512)",
                          "train": ["--config", json.dumps({**NARROW, "quant_heads": 1}),
                                    "--codebook-restart", str(RESTART)], "m2tok": True},
    "m2tok_shared": {"label": "ablation: one codebook shared by 8 heads (narrow)",
                     "train": ["--config", json.dumps({**NARROW, "shared_codebook": True}),
                               "--codebook-restart", str(RESTART)], "m2tok": True},
    "m2tok_narrow_recipe": {"label": "M²Tok narrow, released recipe (lr 5e-5, no restarts)",
                            "train": ["--config", json.dumps(NARROW), "--lr", "5e-5"], "m2tok": True},
    "m2tok_released": {"label": "M²Tok released widths (2048), code restarts, FEWER STEPS",
                       "train": ["--codebook-restart", str(RESTART)], "m2tok": True, "steps": 100},
}


def arm_deltas(chunks):
    """[N, T, 14] absolute → [2N, T, 7] deltas: left arms then right arms."""
    d = chunks - chunks[:, :1]
    return np.concatenate([d[..., :7], d[..., 7:]], 0).astype(np.float32)


def to_bimanual(arms):
    """[2N, T, 7] → [N, T, 14] (inverse of the arm split)."""
    n = len(arms) // 2
    return np.concatenate([arms[:n], arms[n:]], -1)


def train(a):
    names = a.rows.split(",") if a.rows else [n for n, r in ROWS.items() if "train" in r]
    for name in names:
        row = ROWS[name]
        out = a.runs / name
        if (out / "checkpoint.pt").exists() and (out / "done").exists():
            print(f"{name}: already trained ({out})")
            continue
        steps = row.get("steps", a.steps)
        cmd = [sys.executable, "-m", "m2tok.train", "--data", str(a.data / "train.npy"), "--out", str(out),
               "--batch", str(BATCH), "--steps", str(steps), "--lr", str(LR), "--threads", str(a.threads),
               "--log-every", "50"] + row["train"]
        print(f"{name}: {' '.join(cmd)}", flush=True)
        t = time.time()
        subprocess.run(cmd, check=True, stderr=subprocess.DEVNULL if a.quiet else None)
        (out / "done").write_text(json.dumps({"seconds": time.time() - t, "steps": steps}))


def timed_median(fn, reps):
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def rust_row(run, val, rust_bin, work):
    """Convert the run's export, encode + decode val in Rust; (ids, deltas, latency µs, bytes)."""
    gguf = work / f"{run.name}.gguf"
    subprocess.run([str(rust_bin / "m2tok-model"), "convert", "--m2tok", str(run / "m2tok.safetensors"),
                    "--out", str(gguf)], check=True, stdout=subprocess.DEVNULL)
    tok = str(rust_bin / "m2tok-tokenize")
    ids, rec = work / f"{run.name}.ids.npy", work / f"{run.name}.rec.npy"
    np.save(work / "val.npy", val)
    subprocess.run([tok, "encode", str(gguf), str(work / "val.npy"), str(ids)], check=True,
                   stderr=subprocess.DEVNULL)
    subprocess.run([tok, "decode", str(gguf), str(ids), str(rec)], check=True, stderr=subprocess.DEVNULL)
    lat = json.loads(subprocess.run([tok, "latency", str(gguf), str(ids)], check=True, capture_output=True,
                                    text=True).stdout)
    return np.load(ids), np.load(rec), lat, gguf.stat().st_size


@torch.no_grad()
def mismatch_gap(model, x, rust_ids, n):
    """Largest cosine-similarity gap between PyTorch's and Rust's code over every token."""
    c = model.config
    sims = []
    for i in range(0, len(x), 512):
        lat = model.latent(x[i:i + 512])
        f = torch.nn.functional.normalize(lat.view(len(lat), -1, c.quant_heads, c.code_dim), dim=-1)
        sims.append(torch.einsum("brhd,hnd->brhn", f, model.quantizer.normalized_codes()))
    sims = torch.cat(sims).reshape(len(x), -1, c.codes)  # [2n, R·h, codes]
    rust = torch.from_numpy(np.concatenate([rust_ids[:, :rust_ids.shape[1] // 2],
                                            rust_ids[:, rust_ids.shape[1] // 2:]], 0).astype(np.int64)) % c.codes
    best = sims.max(-1).values
    chosen = sims.gather(-1, rust[..., None])[..., 0]
    return float((best - chosen).max())


def evaluate(name, row, train_arms, val_arms, a, work):
    """One row's reconstruction of the validation arms and its costs."""
    res = {"name": name, "label": row["label"]}
    one = val_arms[[0, len(val_arms) // 2]]  # one bimanual chunk: its left and right arm
    if name == "binning":
        tok = Binning().fit(train_arms)
        rec = tok.decode(tok.encode(val_arms), val_arms.shape[1:])
        res["tokens_per_chunk"] = 2 * tok.tokens_per_chunk(val_arms.shape[1:])
        ids1 = tok.encode(one)
        res["torch_decode_us"] = timed_median(lambda: tok.decode(ids1, one.shape[1:]), 200) * 1e6
        res["engine"] = "numpy"
    elif name == "fast":
        tok = Fast(scale=10, vocab=1024, normalize=True).fit(train_arms)
        seqs = tok.encode(val_arms)
        rec = tok.decode(seqs)
        n = len(seqs) // 2
        res["tokens_per_chunk"] = float(np.mean([len(seqs[i]) + len(seqs[n + i]) for i in range(n)]))
        ids1 = tok.encode(one)
        res["torch_decode_us"] = timed_median(lambda: tok.decode(ids1), 200) * 1e6
        res["engine"] = "numpy + tokenizers"
    else:
        run = a.runs / name
        model, meta = load_trained(run)
        x = torch.from_numpy(val_arms)
        with torch.no_grad():
            ids = torch.cat([model.encode(x[i:i + 512]) for i in range(0, len(x), 512)])
            rec = torch.cat([model.decode(ids[i:i + 512]) for i in range(0, len(ids), 512)]).numpy()
        res["tokens_per_chunk"] = 2 * ids.shape[1]
        ids1 = ids[[0, len(ids) // 2]]
        with torch.no_grad():
            res["torch_decode_us"] = timed_median(lambda: model.decode(ids1), 50) * 1e6
        res["engine"] = "PyTorch"
        res["params"] = sum(p.numel() for p in model.parameters())
        log = [json.loads(line) for line in open(run / "log.jsonl")]
        res["steps"] = log[-1]["step"]
        res["train_seconds"] = json.loads((run / "done").read_text())["seconds"] if (run / "done").exists() else None
        res["codes_used_last"] = log[-1]["codes_used"]
        res["log"] = [(e["step"], e["recon"]) for e in log]
        if row.get("m2tok") and a.rust_bin:
            n = len(val_arms) // 2
            bim = to_bimanual(val_arms)
            rids, rrec, lat, size = rust_row(run, bim, a.rust_bin, work)
            # Rust ids are per bimanual chunk: left arm's R·h then right arm's.
            tid = np.concatenate([ids[:n].numpy(), ids[n:].numpy()], 1)
            res["rust_token_agreement"] = float((rids == tid).mean())
            # Each mismatch explained: how much more similar (cosine) PyTorch's code is than
            # the one Rust chose, for the same latent; ~1e-7 means a tie at f32 precision
            # (the Rust search sums in another order).
            res["mismatch_max_cosine_gap"] = mismatch_gap(model, x, rids, n) if (rids != tid).any() else 0.0
            res["rust_vs_torch_max_abs"] = float(np.abs(rrec - to_bimanual(rec)).max())
            res["rust_decode_us"] = lat["median_us"]
            res["rust_decode_p99_us"] = lat["p99_us"]
            res["model_file_bytes"] = size
    err = np.abs(to_bimanual(rec) - to_bimanual(val_arms))  # [N, T, 14]
    res["l1"] = float(err.mean())
    res["l1_left"], res["l1_right"] = float(err[..., :7].mean()), float(err[..., 7:].mean())
    res["max"] = float(err.max())
    res["gripper_l1"] = float(err[..., [6, 13]].mean())
    res["l1_per_dim"] = err.mean((0, 1)).tolist()
    res["max_per_dim"] = err.max((0, 1)).tolist()
    return res


def fmt_us(v):
    return "—" if v is None else f"{v:.0f}"


def render(results, meta):
    dims = [f"L{j}" for j in range(1, 7)] + ["Lg"] + [f"R{j}" for j in range(1, 7)] + ["Rg"]
    out = [f"# Reconstruction on held-out episodes ({meta['val_chunks']} bimanual chunks of 8 × 14)", "",
           f"Data: {meta['data']}: {meta['train_chunks']} training / {meta['val_chunks']} validation chunks "
           f"(split by episode). Every learned row: batch {BATCH}, the same seed and batches, "
           f"{STEPS} steps unless marked. Errors in radians (grippers: normalised opening 0–1), on all "
           "8 steps of every chunk, both arms. Decode time: one bimanual chunk, one thread, median.", "",
           "| tokenizer | tokens / chunk | mean L1 | L1 left | L1 right | max err | gripper L1 "
           "| decode µs (Rust) | decode µs (reference) | steps | params |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        tpc = r["tokens_per_chunk"]
        tpc = f"{tpc:.1f}" if isinstance(tpc, float) else str(tpc)
        out.append(f"| {r['label']} | {tpc} | {r['l1']:.5f} | {r['l1_left']:.5f} | {r['l1_right']:.5f} "
                   f"| {r['max']:.4f} | {r['gripper_l1']:.5f} | {fmt_us(r.get('rust_decode_us'))} "
                   f"| {fmt_us(r['torch_decode_us'])} ({r['engine']}) | {r.get('steps', '—')} "
                   f"| {r.get('params', 0) / 1e6:.2f} M |" if "params" in r else
                   f"| {r['label']} | {tpc} | {r['l1']:.5f} | {r['l1_left']:.5f} | {r['l1_right']:.5f} "
                   f"| {r['max']:.4f} | {r['gripper_l1']:.5f} | — | {fmt_us(r['torch_decode_us'])} "
                   f"({r['engine']}) | — | — |")
    out += ["", "Mean L1 per joint (L = left arm, R = right arm, g = gripper):", "",
            "| tokenizer | " + " | ".join(dims) + " |", "|---|" + "---|" * 14]
    for r in results:
        out.append(f"| {r['name']} | " + " | ".join(f"{v:.4f}" for v in r["l1_per_dim"]) + " |")
    out += ["", "Max error per joint:", "", "| tokenizer | " + " | ".join(dims) + " |", "|---|" + "---|" * 14]
    for r in results:
        out.append(f"| {r['name']} | " + " | ".join(f"{v:.3f}" for v in r["max_per_dim"]) + " |")
    rust = [r for r in results if "rust_token_agreement" in r]
    if rust:
        out += ["", "Rust runtime against PyTorch on the same weights (F32 model files):", "",
                "| tokenizer | token agreement | largest cosine gap of a mismatch | max abs diff of decoded actions "
                "| decode p99 µs | model file |",
                "|---|---|---|---|---|---|"]
        for r in rust:
            out.append(f"| {r['name']} | {100 * r['rust_token_agreement']:.3f} % | {r.get('mismatch_max_cosine_gap', 0):.1e} "
                       f"| {r['rust_vs_torch_max_abs']:.2e} "
                       f"| {r['rust_decode_p99_us']:.0f} | {r['model_file_bytes'] / 1e6:.1f} MB |")
        out += ["", "A mismatch is a tie: the two codes' cosine similarities to the latent differ by at most the "
                "gap shown (f32 rounding; the Rust search sums in another order). Near-duplicate codes, "
                "left by collapse and restarts, make such ties frequent in the short runs."]
    out += ["", "Codes used per head / RVQ layer in the last training batch:", ""]
    for r in results:
        if "codes_used_last" in r:
            out.append(f"- {r['name']}: {'/'.join(map(str, r['codes_used_last']))}")
    out += ["", "Loss curves (reconstruction MSE per step): `recon_loss.png`.", ""]
    return "\n".join(out)


def plot(results, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(9, 5))
    for r in results:
        if "log" in r:
            s, v = zip(*r["log"])
            k = max(1, len(v) // 100)
            smooth = np.convolve(v, np.ones(k) / k, mode="valid")
            ax.plot(s[k - 1:], smooth, label=r["name"])
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("reconstruction MSE (training batch, smoothed)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def table(a):
    torch.set_num_threads(1)
    train_chunks, val_chunks = np.load(a.data / "train.npy"), np.load(a.data / "val.npy")
    train_arms, val_arms = arm_deltas(train_chunks), arm_deltas(val_chunks)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, row in ROWS.items():
            if "train" in row and not (a.runs / name / "checkpoint.pt").exists():
                print(f"{name}: not trained, skipped", file=sys.stderr)
                continue
            results.append(evaluate(name, row, train_arms, val_arms, a, Path(tmp)))
            print(f"{name}: L1 {results[-1]['l1']:.5f}", file=sys.stderr)
    meta = {"data": str(a.data), "train_chunks": len(train_chunks), "val_chunks": len(val_chunks)}
    text = render(results, meta)
    print(text)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(text)
    a.out.with_suffix(".json").write_text(json.dumps({"meta": meta, "rows": [
        {k: v for k, v in r.items() if k != "log"} for r in results]}, indent=1))
    plot(results, a.out.parent / "recon_loss.png")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("cmd", choices=["train", "table"])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--runs", type=Path, required=True)
    ap.add_argument("--rows", default="")
    ap.add_argument("--steps", type=int, default=STEPS)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quiet", action="store_true", help="hide the progress bars")
    ap.add_argument("--out", type=Path, default=Path("benches/results/recon.md"))
    ap.add_argument("--rust-bin", type=Path, default=None, help="directory with m2tok-model and m2tok-tokenize")
    a = ap.parse_args()
    train(a) if a.cmd == "train" else table(a)


if __name__ == "__main__":
    main()
