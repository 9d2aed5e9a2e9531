#!/usr/bin/env python3
"""The PyTorch policy worker (`vla.policy_pipe`) and the recorded-observation agreement
(`vla.agree_recorded`) on a tiny random VLA:
1. the worker's chunk and ids equal `ReferencePolicy.step` in-process, request by request
   (two different observations, so a worker that answers the first one twice fails);
2. a truncated request and a NaN joint state end the worker with a message, not a hang;
3. `agree_recorded` on the F32 conversion of the same model reports 100 % agreement and
   identical answers, and on a model converted from other weights reports less.

usage: python -m vla.test_policy_pipe BIN_DIR WORKDIR
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from vla.convert import convert_checkpoint
from vla.make_tiny import make
from vla.reference import load_dir
from vla.train import text_ids

INSTRUCTION = "transfer the cube to the other arm"


def observation(rng):
    frame = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    qpos = rng.uniform(-1.5, 1.5, 14).astype(np.float32)
    return frame, qpos


def request(frame, qpos):
    return np.ascontiguousarray(frame, np.uint8).tobytes() + np.ascontiguousarray(qpos, "<f4").tobytes()


def worker(model, bin_dir):
    return subprocess.Popen([sys.executable, "-m", "vla.policy_pipe", str(model), "--instruction", INSTRUCTION,
                             "--text-bin", str(bin_dir / "m2tok-text"), "--threads", "1"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def main():
    bin_dir, work = Path(sys.argv[1]).resolve(), Path(sys.argv[2]).resolve()
    work.mkdir(parents=True, exist_ok=True)
    ckpt = make(work / "ckpt", seed=0, byte_tokenizer=True)
    other = make(work / "other", seed=1, byte_tokenizer=True)
    ref = load_dir(ckpt)
    words = text_ids(ckpt / "tokenizer.json", bin_dir / "m2tok-text")(INSTRUCTION)
    rng = np.random.default_rng(3)
    obs = [observation(rng) for _ in range(2)]
    n_ids = 2 * ref.latent_steps * ref.heads
    k = ref.m2tok.config.chunk_len

    p = worker(ckpt, bin_dir)
    for frame, qpos in obs:
        p.stdin.write(request(frame, qpos))
        p.stdin.flush()
        chunk = np.frombuffer(p.stdout.read(k * 14 * 4), "<f4").reshape(k, 14)
        ids = np.frombuffer(p.stdout.read(n_ids * 4), "<i4")
        want = ref.step(frame, qpos, words)
        assert (ids == want["action_ids"]).all(), "worker's ids differ from the in-process reference"
        # Equal ids, so the chunks differ only by the summation order of other thread counts.
        assert np.allclose(chunk, want["chunk"], atol=1e-5), "worker's chunk differs from the reference"
    p.stdin.close()
    assert p.wait(60) == 0, p.stderr.read().decode()
    print("policy_pipe: 2 of 2 answers equal the in-process reference: ok")

    p = worker(ckpt, bin_dir)
    _, err = p.communicate(request(*obs[0])[:1000], timeout=120)
    assert p.returncode != 0 and b"partial request" in err, err.decode()
    bad = obs[0][1].copy()
    bad[4] = np.nan
    p = worker(ckpt, bin_dir)
    _, err = p.communicate(request(obs[0][0], bad), timeout=120)
    assert p.returncode != 0 and b"NaN" in err, err.decode()
    print("policy_pipe: a truncated request and a NaN joint state end the worker with a message: ok")

    rec = work / "rec.npz"
    np.savez(rec, frame=np.stack([o[0] for o in obs]), qpos=np.stack([o[1] for o in obs]),
             episode=np.zeros(2, np.int64), tick=np.array([0, 8]))
    for src, name in ((ckpt, "same.gguf"), (other, "other.gguf")):
        convert_checkpoint(bin_dir, src, work / name).check_returncode()
    out = work / "agree.json"
    subprocess.run([sys.executable, "-m", "vla.agree_recorded", str(ckpt), str(rec), str(work / "same.gguf"),
                    str(work / "other.gguf"), "--bin", str(bin_dir), "--json", str(out)], check=True,
                   stdout=subprocess.DEVNULL)
    rows = {r["file"]: r for r in json.loads(out.read_text())}
    assert rows["same.gguf"]["token_agreement"] == 1.0 and rows["same.gguf"]["answers_identical"] == 2, rows
    assert rows["other.gguf"]["token_agreement"] < 0.9, rows
    print(f"agree_recorded: same weights 100 %, other weights {100 * rows['other.gguf']['token_agreement']:.0f} %: ok")
    print("test_policy_pipe: 3 passed")


if __name__ == "__main__":
    main()
