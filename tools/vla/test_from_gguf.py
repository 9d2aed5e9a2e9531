#!/usr/bin/env python3
"""`vla.from_gguf` on a tiny random VLA converted by `m2tok-model`:
1. F32: every tensor the file holds comes back bit for bit, the ones it does not hold are
   exactly SigLIP's layers after the feature layer, its post-layernorm and head; vla.json
   and tokenizer.json come back; the directory converts again to the same bytes; and the
   reference policy on it gives the original's ids and chunk on two observations;
2. Q8_0: the tensors come back dequantized, close to the originals, and marked inexact;
3. a truncated file and an action-tokenizer-only file are refused with a message.

usage: python -m vla.test_from_gguf BIN_DIR WORKDIR
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from vla.convert import convert_checkpoint
from vla.from_gguf import FromGgufError, import_gguf
from vla.make_tiny import make
from vla.reference import load_dir
from vla.train import text_ids

INSTRUCTION = "insert the peg into the socket"
FLAGS = ("--decode", "parallel", "--anchor", "none")


def state(d):
    """Every tensor of a checkpoint directory, with its part's name in front."""
    d = Path(d)
    out = {}
    for part in ("lm", "vision"):
        for k, v in load_file(d / part / "model.safetensors").items():
            out[f"{part}/{k.removeprefix('vision_model.')}"] = v.float()
    for part in ("projectors", "m2tok"):
        out.update({f"{part}/{k}": v.float() for k, v in load_file(d / f"{part}.safetensors").items()})
    return out


def main():
    bin_dir, work = Path(sys.argv[1]).resolve(), Path(sys.argv[2]).resolve()
    work.mkdir(parents=True, exist_ok=True)
    ckpt = make(work / "ckpt", seed=4, byte_tokenizer=True)
    # As the trainer's export writes it: the decoding and anchor the file is converted with.
    meta = {**json.loads((ckpt / "vla.json").read_text()), "decode": "parallel", "anchor": "none"}
    (ckpt / "vla.json").write_text(json.dumps(meta, indent=1))
    gguf = work / "f32.gguf"
    convert_checkpoint(bin_dir, ckpt, gguf, *FLAGS).check_returncode()

    back = work / "back"
    report = import_gguf(gguf, back)
    assert not report["inexact"], report["inexact"]
    want, got = state(ckpt), state(back)
    assert want.keys() == got.keys(), sorted(set(want) ^ set(got))[:5]
    layers = json.loads((ckpt / "vision" / "config.json").read_text())["num_hidden_layers"]
    unused = {k for k in want if k.startswith(("vision/post_layernorm.", "vision/head.",
                                               f"vision/encoder.layers.{layers - 1}."))}
    assert unused and {f"vision/{k.removeprefix('vision_model.')}" for k in report["kept_init"]} == unused
    differ = [k for k in want if k not in unused and not torch.equal(want[k], got[k])]
    assert not differ, f"tensors that did not come back bit for bit: {differ[:5]}"
    meta_back = json.loads((back / "vla.json").read_text())
    assert meta_back == meta, (meta, meta_back)
    assert (ckpt / "tokenizer.json").read_text() == (back / "tokenizer.json").read_text()
    again = work / "again.gguf"
    convert_checkpoint(bin_dir, back, again, *FLAGS).check_returncode()
    assert again.read_bytes() == gguf.read_bytes(), "the imported directory converts to other bytes"
    print(f"from_gguf F32: {len(want) - len(unused)} tensors bit for bit, {len(unused)} unused ones at init, "
          f"vla.json, tokenizer and a byte-identical reconversion: ok")

    ref, imported = load_dir(ckpt), load_dir(back)
    words = text_ids(ckpt / "tokenizer.json", bin_dir / "m2tok-text")(INSTRUCTION)
    rng = np.random.default_rng(5)
    for _ in range(2):
        frame = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        qpos = rng.uniform(-1.5, 1.5, 14).astype(np.float32)
        a, b = ref.step(frame, qpos, words), imported.step(frame, qpos, words)
        assert (a["action_ids"] == b["action_ids"]).all() and np.array_equal(a["chunk"], b["chunk"])
    print("from_gguf: the reference policy on the imported directory gives the original's ids and chunk: ok")

    q8 = work / "q8.gguf"
    convert_checkpoint(bin_dir, ckpt, q8, *FLAGS, "--type", "all=q8_0").check_returncode()
    report = import_gguf(q8, work / "back_q8")
    assert report["inexact"], "a Q8_0 file reported as exact"
    got = state(work / "back_q8")
    worst = max(float((got[k] - want[k]).abs().max() / want[k].abs().max().clamp_min(1e-12))
                for k in want if k not in unused)
    assert 0 < worst < 0.01, worst
    print(f"from_gguf Q8_0: {len(report['inexact'])} tensors dequantized, worst error {worst:.2e} of a tensor's "
          f"largest value: ok")

    cut = work / "cut.gguf"
    cut.write_bytes(gguf.read_bytes()[: gguf.stat().st_size // 2])
    tok_only = work / "tok_only.gguf"
    subprocess.run([str(bin_dir / "m2tok-model"), "convert", "--m2tok", str(ckpt / "m2tok.safetensors"),
                    "--out", str(tok_only)], check=True, capture_output=True)
    for bad, why in ((cut, "not a readable GGUF"), (tok_only, "not a VLA")):
        try:
            import_gguf(bad, work / f"refused_{bad.stem}")
        except FromGgufError as e:
            assert why in str(e), e
        else:
            raise AssertionError(f"{bad.name} was imported")
    print("from_gguf: a truncated file and an action-tokenizer-only file are refused with a message: ok")
    print("test_from_gguf: 4 passed")


if __name__ == "__main__":
    main()
