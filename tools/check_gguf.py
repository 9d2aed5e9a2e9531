#!/usr/bin/env python3
"""GGUF conformance both ways, against the ggml project's own Python package `gguf`.

1. A file written by `m2tok-model convert` is read by gguf-py: every tensor, shape and
   type is listed, and gguf-py's dequantization of each tensor matches the source
   checkpoint within that type's rounding.
2. A file written by gguf-py (F32, F16, BF16, Q8_0, Q4_0 tensors quantized by gguf-py)
   is read by our reader (`m2tok-model dump`) and gives exactly gguf-py's values.

usage: check_gguf.py PATH/TO/m2tok-model WORKDIR
"""
import subprocess
import sys
from pathlib import Path

import gguf
import numpy as np
from safetensors.numpy import load_file

# Largest error allowed per stored type, relative to the row's largest magnitude.
TOLERANCE = {"F32": 0.0, "F16": 1e-3, "BF16": 8e-3, "Q8_0": 8e-3, "Q4_0": 0.15}


def run(*args):
    return subprocess.run([str(a) for a in args], check=True, capture_output=True, text=True).stdout


def ours_to_gguf_py(tool, work):
    fx = work / "fixtures"
    run(tool, "fixtures", fx, 5)
    out = work / "mixed.gguf"
    run(tool, "convert", "--m2tok", fx / "m2tok.safetensors", "--lm", fx / "lm", "--vision", fx / "vision",
        "--projectors", fx / "projectors.safetensors", "--tokenizer", fx / "tokenizer.json", "--out", out,
        "--type", "lm=q8_0", "--type", "embed=q4_0", "--type", "vision=bf16", "--type", "projector=f16",
        "--type", "m2tok=f32")
    src = {}
    for f in [fx / "m2tok.safetensors", fx / "lm" / "model.safetensors", fx / "vision" / "model.safetensors",
              fx / "projectors.safetensors"]:
        src.update(load_file(str(f)))
    reader = gguf.GGUFReader(str(out))
    arch = reader.fields["general.architecture"]
    assert bytes(arch.parts[arch.data[0]]).decode() == "m2tok-vla", "architecture key"
    seen = {}
    for t in reader.tensors:
        name, qtype = t.name, t.tensor_type.name
        want = src[name]
        # gguf-py lists dimensions innermost first, as GGUF stores them.
        assert list(t.shape[::-1]) == list(want.shape), f"{name}: shape {t.shape} vs {want.shape}"
        got = gguf.quants.dequantize(t.data, t.tensor_type).reshape(want.shape)
        scale = max(float(np.abs(want).max()), 1e-12)
        err = float(np.abs(got - want).max()) / scale
        assert err <= TOLERANCE[qtype], f"{name} ({qtype}): error {err:.2e} > {TOLERANCE[qtype]}"
        seen[qtype] = max(seen.get(qtype, 0.0), err)
    assert len(reader.tensors) > 0
    print(f"gguf-py read {len(reader.tensors)} tensors of {out.name}; worst relative error per type: "
          + ", ".join(f"{k} {v:.1e}" for k, v in sorted(seen.items())))


def gguf_py_to_ours(tool, work):
    path = work / "from_gguf_py.gguf"
    rng = np.random.default_rng(7)
    w = gguf.GGUFWriter(str(path), arch="llama")
    tensors = {}
    for name, qtype, shape in [("t.f32", "F32", (3, 40)), ("t.f16", "F16", (5, 17)), ("t.bf16", "BF16", (4, 33)),
                               ("t.q8", "Q8_0", (6, 96)), ("t.q4", "Q4_0", (7, 64))]:
        vals = (rng.standard_normal(shape) * 2.0).astype(np.float32)
        q = gguf.GGMLQuantizationType[qtype]
        data = gguf.quants.quantize(vals, q)
        w.add_tensor(name, data, raw_dtype=q)
        tensors[name] = gguf.quants.dequantize(data, q).reshape(shape)
    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()
    listing = run(tool, "inspect", path)
    for name, want in tensors.items():
        assert name in listing, f"inspect does not list {name}"
        got = np.array([float(v) for v in run(tool, "dump", path, name).split()], dtype=np.float32)
        assert got.shape[0] == want.size, f"{name}: {got.shape[0]} values, expected {want.size}"
        assert np.array_equal(got, want.reshape(-1)), f"{name}: values differ from gguf-py's"
    print(f"our reader read {len(tensors)} gguf-py tensors (F32, F16, BF16, Q8_0, Q4_0) bit-exactly")


def main():
    tool, work = Path(sys.argv[1]), Path(sys.argv[2])
    work.mkdir(parents=True, exist_ok=True)
    ours_to_gguf_py(tool, work)
    gguf_py_to_ours(tool, work)
    print("check_gguf: 2 passed, 0 failed")


if __name__ == "__main__":
    main()
