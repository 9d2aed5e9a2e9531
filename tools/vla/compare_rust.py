#!/usr/bin/env python3
"""The Rust policy against the PyTorch reference (transformers) on the same tiny random
weights and the same observations, stage by stage.

For each weight-type combination: convert the checkpoints with `m2tok-model convert`,
run `m2tok-policy step` on N random observations, run `vla.reference` on the same ones,
and report per stage the max relative error (max |rust − ref| / max |ref| over the
stage's tensor), the resized frame's exact agreement, and greedy token agreement. Every
row has a pass condition (BOUNDS below): the F32 row ≤ 1e-4 at every stage and 100 %
token agreement; the other rows are compared with the F32 reference, so their errors are
the quantization's, bounded per stage and with a token-agreement floor (how each bound
was set is written beside it). Rows that name a fast path (AMX, int8 activations) also
require that it ran when M2TOK_EXPECT names it (amx, vnni).

usage: python -m vla.compare_rust [--bin target/release] [--obs 8] [--types all]
       [--out FILE.md] [--keep DIR]
"""
import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from vla.make_tiny import make
from vla.reference import load_dir

TYPES = {
    "f32": ["all=f32"],
    "bf16": ["all=bf16", "m2tok=f32"],
    "vision bf16, lm q8_0": ["all=f32", "vision=bf16", "projector=bf16", "lm=q8_0", "embed=q8_0"],
    "vision bf16, lm q4_0": ["all=f32", "vision=bf16", "projector=bf16", "lm=q4_0", "embed=q8_0"],
    "lm q8_0, int8 activations": ["all=f32", "vision=bf16", "projector=bf16", "lm=q8_0", "embed=q8_0"],
    "lm q4_0, int8 activations": ["all=f32", "vision=bf16", "projector=bf16", "lm=q4_0", "embed=q8_0"],
    "f32, AMX": ["all=f32"],
    "lm q8_0, int8 activations, AMX": ["all=f32", "vision=bf16", "projector=bf16", "lm=q8_0", "embed=q8_0"],
}
# Runtime options per row: int8 decode activations are the runtime's default for Q8_0/Q4_0
# weights, so the plain rows turn them off (without AVX-512 VNNI the runtime ignores the
# option and each int8 row equals the one above it).
FLAGS = {
    "vision bf16, lm q8_0": ["--no-int8"],
    "vision bf16, lm q4_0": ["--no-int8"],
    "lm q8_0, int8 activations": ["--int8"],
    "lm q4_0, int8 activations": ["--int8"],
    "f32, AMX": ["--amx"],
    "lm q8_0, int8 activations, AMX": ["--int8", "--amx"],
}
# Pass conditions: max relative error per stage and the token-agreement floor.
# - f32: the same arithmetic as the reference up to summation order: 1e-4, 100 %.
# - bf16 weights (and AMX, which rounds the activations of prefill-sized products to
#   bf16): one bf16 rounding is ≤ 2^-8 ≈ 4e-3 relative per value; measured 5e-3–9e-3 after
#   the layers on these models, bounded at 3e-2 (≈ 4× the measurement, ≈ 8 roundings).
# - q8_0 LM (32-value blocks, 8-bit codes, ≤ 1/254 of the block max per weight): measured
#   1.3e-2 at prefill and logits, bounded at 5e-2.
# - q4_0 LM (4-bit codes, ≤ 1/30 of the block max per weight): measured 0.19–0.28,
#   bounded at 0.6.
# - deltas and the chunk follow from tokens: one flipped token moves a delta by a code's
#   width, so they are bounded loosely (deltas 2.0, chunk 0.2) and the tokens by the floor:
#   measured agreement minus a margin: bf16 98.8 % → 95 %, q8_0 98.1–98.9 % → 93 %,
#   q4_0 64.8–66.9 % → 55 % (over 8–64 observations). A wrong scale or a swapped tensor
#   falls towards chance (1/16 per head).
LOOSE = {"deltas": 2.0, "chunk": 0.2}
BF16 = {"vision": 3e-2, "image_embeddings": 3e-2, "prefill_hidden": 3e-2, "step_logits": 3e-2, **LOOSE}
Q8 = {**BF16, "prefill_hidden": 5e-2, "step_logits": 5e-2}
Q4 = {**BF16, "prefill_hidden": 0.6, "step_logits": 0.6}
BOUNDS = {
    "f32": ({s: 1e-4 for s in ["vision", "image_embeddings", "prefill_hidden", "step_logits", "deltas", "chunk"]},
            1.0),
    "bf16": (BF16, 0.95),
    "vision bf16, lm q8_0": (Q8, 0.93),
    "vision bf16, lm q4_0": (Q4, 0.55),
    "lm q8_0, int8 activations": (Q8, 0.93),
    "lm q4_0, int8 activations": (Q4, 0.55),
    "f32, AMX": (BF16, 0.95),
    "lm q8_0, int8 activations, AMX": (Q8, 0.93),
}
STAGES = ["vision", "image_embeddings", "prefill_hidden", "step_logits", "deltas", "chunk"]
REF_NAME = {"image_embeddings": "projector"}


def rel(a, b):
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-30))


def observation(rng, text_len):
    frame = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    # Smooth structure too, so the resize's antialiasing matters, not only noise.
    yy, xx = np.mgrid[0:480, 0:640]
    frame[..., 0] = ((np.sin(xx / 23.0) + np.cos(yy / 17.0)) * 60 + 128).astype(np.uint8)
    qpos = rng.uniform(-2.0, 2.0, 14).astype(np.float32)
    qpos[rng.integers(0, 14)] = 3.5  # beyond the state range: must clip to the last bin
    text = rng.integers(0, 200, text_len).astype(np.uint32)
    return frame, qpos, text


class Agreement:
    """Greedy answers of one model file against another source's on the same observations:
    the fraction of action ids equal, the answers wholly equal, the largest chunk
    difference (rad)."""

    HEADER = "| model file | token agreement | identical answers | max chunk difference (rad) |\n|---|---|---|---|"

    def __init__(self, name):
        self.name, self.same, self.whole, self.dchunk = name, [], 0, 0.0

    def add(self, ids, ref_ids, chunk, ref_chunk):
        eq = np.asarray(ids).astype(np.int64) == np.asarray(ref_ids).astype(np.int64)
        self.same.append(eq.mean())
        self.whole += int(eq.all())
        self.dchunk = max(self.dchunk, float(np.abs(np.reshape(chunk, np.shape(ref_chunk)) - ref_chunk).max()))

    def row(self):
        return {"file": self.name, "observations": len(self.same), "token_agreement": float(np.mean(self.same)),
                "answers_identical": self.whole, "max_chunk_diff_rad": self.dchunk}

    @staticmethod
    def line(r):
        return (f"| {r['file']} | {100 * r['token_agreement']:.1f} % | {r['answers_identical']}/{r['observations']} "
                f"| {r['max_chunk_diff_rad']:.4f} |")


def run_rust(bin_dir, gguf, obs, work, flags=()):
    frame, qpos, text = obs
    inp, out = work / "in", work / "out"
    inp.mkdir(exist_ok=True)
    np.save(inp / "frame.npy", frame)
    np.save(inp / "qpos.npy", qpos)
    np.save(inp / "text.npy", text)
    subprocess.run([str(bin_dir / "m2tok-policy"), "step", str(gguf), str(inp), str(out), "--threads", "1",
                    *flags], check=True, stderr=subprocess.DEVNULL)
    res = {p.stem: np.load(p) for p in out.glob("*.npy")}
    # Which paths the step used (m2tok-policy writes them beside the tensors).
    res["_report"] = json.loads((out / "times.json").read_text())
    return res


def expected(cap):
    """Whether M2TOK_EXPECT names capability `cap` (as kernels::cpu::expected)."""
    import os
    return cap in [c.strip() for c in os.environ.get("M2TOK_EXPECT", "").split(",")]


def compare(ref, rust):
    row = {"resized_exact": None}
    for s in STAGES:
        r = ref[REF_NAME.get(s, s)]
        if s == "step_logits":
            # Logits after the first disagreeing token follow another prefix: compare
            # only the passes up to and including the first mismatch.
            same = rust["action_ids"] == ref["action_ids"]
            upto = int(np.argmin(same)) + 1 if not same.all() else len(same)
            row[s] = rel(rust[s][:upto], r[:upto])
        else:
            row[s] = rel(rust[s].reshape(r.shape), r)
    row["agree"] = float((rust["action_ids"] == ref["action_ids"]).mean())
    row["prompt_ids_equal"] = bool((rust["prompt_ids"].astype(np.int64) == ref["prompt_ids"]).all())
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", type=Path, default=Path("target/release"))
    ap.add_argument("--obs", type=int, default=8)
    ap.add_argument("--types", default="all", help="comma-separated keys of TYPES, or all")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--keep", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(1)
    names = list(TYPES) if a.types == "all" else a.types.split(",")
    tmp = tempfile.TemporaryDirectory()
    work = a.keep or Path(tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    ckpt = make(work / "ckpt", seed=0)
    ref = load_dir(ckpt)
    # The reference runs the tower's layers itself (skipping the unused last one); it
    # must equal transformers' own hidden_states[-2].
    with torch.no_grad():
        pix = torch.randn(1, 3, 224, 224)
        own = ref.vision_features(pix)
        hf = ref.vision(pixel_values=pix, output_hidden_states=True).hidden_states[-2][0]
    assert torch.equal(own, hf), "reference vision path differs from hidden_states[-2]"
    rng = np.random.default_rng(7)
    # Text lengths cover padding, exactly full, and truncation (41 > 40 slots).
    lengths = [9, 40, 41, 1, 17, 33, 5, 23]
    observations = [observation(rng, lengths[i % len(lengths)]) for i in range(a.obs)]
    refs = []
    for o in observations:
        from vla.reference import pil_bicubic
        r = ref.step(*o)
        r["resized"] = pil_bicubic(o[0], 224)
        refs.append(r)
    rows, failures = [], []
    for name in names:
        gguf = work / f"{name.replace(' ', '_').replace(',', '')}.gguf"
        cmd = [str(a.bin / "m2tok-model"), "convert", "--m2tok", str(ckpt / "m2tok.safetensors"), "--lm",
               str(ckpt / "lm"), "--vision", str(ckpt / "vision"), "--projectors",
               str(ckpt / "projectors.safetensors"), "--tokenizer", str(ckpt / "tokenizer.json"),
               "--out", str(gguf)]
        for t in TYPES[name]:
            cmd += ["--type", t]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        per = []
        ran = {"amx": True, "int8": True}
        for o, r in zip(observations, refs):
            rust = run_rust(a.bin, gguf, o, work, FLAGS.get(name, ()))
            for k in ran:
                ran[k] &= bool(rust["_report"].get(k, False))
            c = compare(r, rust)
            c["resized_exact"] = bool((rust["resized"] == r["resized"]).all())
            per.append(c)
        agg = {"types": name, "bytes": gguf.stat().st_size, "obs": len(per)}
        for s in STAGES:
            agg[s] = max(p[s] for p in per)
        agg["agree"] = float(np.mean([p["agree"] for p in per]))
        agg["resized_exact"] = all(p["resized_exact"] for p in per)
        agg["prompt_ids_equal"] = all(p["prompt_ids_equal"] for p in per)
        rows.append(agg)
        bounds, floor = BOUNDS[name]
        # `not (x <= b)` so that NaN fails too.
        bad = [f"{s} {agg[s]:.2e} > {bounds[s]:.0e}" for s in STAGES if not agg[s] <= bounds[s]]
        if bad or not agg["agree"] >= floor or not agg["resized_exact"] or not agg["prompt_ids_equal"]:
            failures.append(f"{name}: {bad}; agreement {100 * agg['agree']:.2f} % (floor {100 * floor:.0f} %); "
                            f"resize exact {agg['resized_exact']}; prompt ids equal {agg['prompt_ids_equal']}")
        flags = FLAGS.get(name, ())
        if "--amx" in flags and expected("amx") and not ran["amx"]:
            failures.append(f"{name}: AMX expected (M2TOK_EXPECT) but the policy did not use it")
        if "--int8" in flags and expected("vnni") and not ran["int8"]:
            failures.append(f"{name}: int8 activations expected (M2TOK_EXPECT=vnni) but not used")
    lines = [f"Rust policy vs PyTorch/transformers reference, tiny random VLA, {a.obs} observations "
             "(max relative error per stage = max|rust − ref| / max|ref|; token agreement over all "
             "action tokens):", "",
             "| weights | file bytes | resize exact | prompt ids | vision | projector | prefill hidden "
             "| step logits | deltas | chunk | token agreement | floor |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['types']} | {r['bytes']} | {'yes' if r['resized_exact'] else 'NO'} "
                     f"| {'equal' if r['prompt_ids_equal'] else 'DIFFER'} | "
                     + " | ".join(f"{r[s]:.2e}" for s in STAGES)
                     + f" | {100 * r['agree']:.2f} % | {100 * BOUNDS[r['types']][1]:.0f} % |")
    text = "\n".join(lines)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")
        a.out.with_suffix(".json").write_text(json.dumps(rows, indent=1))
    if failures:
        print("FAILED: " + "; ".join(failures), file=sys.stderr)
        sys.exit(1)
    print("vla compare: 1 passed, 0 failed")


if __name__ == "__main__":
    main()
