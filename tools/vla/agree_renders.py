#!/usr/bin/env python3
"""Whether a cheaper render changes the policy's answer: the Rust policy (`m2tok-policy
step`) on the same states rendered two ways (`sim/render_pairs.py`), per model file: the
fraction of action ids equal, the answers wholly equal, and the largest chunk difference
(rad).

usage: python -m vla.agree_renders A.npz B.npz FILE.gguf [FILE.gguf ...] [--bin target/release]
       [--model MODEL_DIR] [--instruction TEXT]
"""
import argparse
import tempfile
from pathlib import Path

import numpy as np

from vla.compare_rust import Agreement, run_rust
from vla.train import text_ids


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("gguf", type=Path, nargs="+")
    ap.add_argument("--bin", type=Path, default=Path("target/release"))
    ap.add_argument("--model", type=Path, required=True, help="the checkpoint directory (its tokenizer.json)")
    ap.add_argument("--instruction", default="transfer the cube to the other arm")
    a = ap.parse_args()
    ra, rb = np.load(a.a), np.load(a.b)
    if not np.array_equal(ra["qpos"], rb["qpos"]):
        raise SystemExit("agree_renders: the two records are not of the same states")
    words = np.array(text_ids(a.model / "tokenizer.json", a.bin.resolve() / "m2tok-text")(a.instruction), np.uint32)
    print(f"the same {len(ra['qpos'])} states, {a.a.name} against {a.b.name}")
    print(Agreement.HEADER)
    with tempfile.TemporaryDirectory() as tmp:
        for g in a.gguf:
            agree = Agreement(g.name)
            for i, q in enumerate(ra["qpos"]):
                out = []
                for tag, rec in (("a", ra), ("b", rb)):
                    work = Path(tmp) / f"{g.stem}-{i}-{tag}"
                    work.mkdir()
                    out.append(run_rust(a.bin, g, (rec["frame"][i], q.astype(np.float32), words), work))
                agree.add(out[0]["action_ids"], out[1]["action_ids"], out[0]["chunk"], out[1]["chunk"])
            print(Agreement.line(agree.row()))


if __name__ == "__main__":
    main()
