#!/usr/bin/env python3
"""Where a trained policy's chunks go wrong, open loop, on its held-out episodes: for each
stored frame the policy's teacher-forced greedy ids (one forward pass, the demonstration's
earlier tokens in the answer) decoded by the policy's M²Tok, against the demonstration's
chunk (`a[t:t+k] − qpos[t]`) and against the tokenizer's own reconstruction of it (the
demonstration's ids decoded). RMS over the arm joints (rad), token accuracy, per 40-tick
phase of the episode. Where the policy's error equals the tokenizer's, the tokens are
right and the limit is the tokenizer; where it is larger, the policy.

usage: python -m vla.chunk_error MODEL_DIR RUN_JSON [--text-bin BIN] [--phase 40]
       (MODEL_DIR: vla.train's model/ export; RUN_JSON: its run.json, for the held-out episodes)
"""
import argparse
import json
from pathlib import Path

import numpy as np
import torch

from vla.episodes import read_episode
from vla.reference import load_dir
from vla.train import TrainableVLA, build_samples, pixels, text_ids

ARM = list(range(6)) + list(range(7, 13))  # the grippers' normalised openings left out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", type=Path)
    ap.add_argument("run", type=Path)
    ap.add_argument("--text-bin", type=Path, default=Path(__file__).resolve().parents[2] / "target/release/m2tok-text")
    ap.add_argument("--phase", type=int, default=40, help="ticks per reported phase")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    run = json.loads(a.run.read_text())
    # run.json paths are relative to where vla.train ran (tools/ in train_policy.sh).
    base = Path(run.get("cwd", Path(__file__).resolve().parents[1]))
    paths = [p if p.is_absolute() else base / p for p in map(Path, run["val_episodes"])]
    if not paths:
        raise SystemExit("chunk_error: the run held out no episodes")
    ref = load_dir(a.model)
    frame_hw = tuple(int(v) for v in run.get("frame", "480x640").split("x"))
    data = build_samples(ref, paths, frame_hw, text_ids(a.model / "tokenizer.json", a.text_bin))
    model = TrainableVLA(ref).eval()
    chosen = []
    with torch.no_grad():
        for i in range(0, len(data["frames"]), 32):
            sl = slice(i, i + 32)
            chosen.append(model(pixels(data["frames"][sl], ref.mean, ref.std), data["prompt"][sl], data["mask"][sl],
                                data["img_at"], data["ids"][sl], choices=True)[3])
    chosen = torch.cat(chosen)
    true = data["ids"]

    def decode(ids):
        with torch.no_grad():
            return torch.cat([ref.m2tok.decode(ids[:, arm]) for arm in range(2)], -1).numpy()

    policy, tokenizer = decode(chosen), decode(true)
    k = ref.m2tok.config.chunk_len
    episodes = {str(p): read_episode(p, frame_hw, k) for p in paths}
    demo = np.stack([episodes[p].action[t:t + k] - episodes[p].qpos[t] for p, t in data["where"]])
    ticks = np.array([t for _, t in data["where"]])
    rms = lambda x, s: float(np.sqrt(((x[s][..., ARM] - demo[s][..., ARM]) ** 2).mean()))
    print(f"{len(ticks)} held-out samples from {len(paths)} episodes")
    print("| ticks | samples | token accuracy | policy RMS (rad) | tokenizer RMS (rad) |\n|---|---|---|---|---|")
    for lo in range(0, int(ticks.max()) + 1, a.phase):
        s = (ticks >= lo) & (ticks < lo + a.phase)
        if s.any():
            acc = (chosen[s] == true[s]).float().mean().item()
            print(f"| {lo}–{lo + a.phase - 1} | {s.sum()} | {acc:.3f} | {rms(policy, s):.4f} | {rms(tokenizer, s):.4f} |")
    s = np.ones(len(ticks), bool)
    print(f"| all | {s.sum()} | {(chosen == true).float().mean().item():.3f} | {rms(policy, s):.4f} | "
          f"{rms(tokenizer, s):.4f} |")


if __name__ == "__main__":
    main()
