#!/usr/bin/env python3
"""Rust and PyTorch greedy token agreement on observations recorded from a closed loop
(`sim/closed_loop.py --record FILE.npz`): the trained policy's real inputs, not random
ones. Each observation goes through `m2tok-policy step` on each model file given and
through the PyTorch reference (`vla.reference`) on the checkpoint the files were converted
from; per file: the fraction of action ids equal, the observations whose whole answer is
equal, and the max difference of the chunks (rad).

usage: python -m vla.agree_recorded MODEL_DIR REC.npz FILE.gguf [FILE.gguf ...]
       [--bin target/release] [--instruction TEXT] [--flags "--no-int8"] [--json OUT]
"""
import argparse
import json
import shlex
import tempfile
from pathlib import Path

import numpy as np

from vla.compare_rust import Agreement, run_rust
from vla.reference import load_dir
from vla.train import text_ids


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model", type=Path)
    ap.add_argument("record", type=Path)
    ap.add_argument("gguf", type=Path, nargs="+")
    ap.add_argument("--bin", type=Path, default=Path("target/release"))
    ap.add_argument("--instruction", default="transfer the cube to the other arm")
    ap.add_argument("--flags", default="", help="extra m2tok-policy flags for every file")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    rec = np.load(a.record)
    if not {"frame", "qpos"} <= set(rec.files):
        raise SystemExit(f"agree_recorded: {a.record} has no frame/qpos arrays (keys: {rec.files})")
    ref = load_dir(a.model)
    words = np.array(text_ids(a.model / "tokenizer.json", a.bin.resolve() / "m2tok-text")(a.instruction), np.uint32)
    refs = [ref.step(f, q, words) for f, q in zip(rec["frame"], rec["qpos"])]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for g in a.gguf:
            agree = Agreement(g.name)
            for i, (f, q) in enumerate(zip(rec["frame"], rec["qpos"])):
                work = Path(tmp) / f"{g.stem}-{i}"
                work.mkdir()
                r = run_rust(a.bin, g, (f, q.astype(np.float32), words), work, shlex.split(a.flags))
                agree.add(r["action_ids"], refs[i]["action_ids"], r["chunk"], refs[i]["chunk"])
            rows.append(agree.row())
    print(f"Rust vs PyTorch on {len(refs)} observations recorded in closed loop ({a.record.name})")
    print(Agreement.HEADER)
    for r in rows:
        print(Agreement.line(r))
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
