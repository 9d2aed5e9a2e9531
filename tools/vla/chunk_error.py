#!/usr/bin/env python3
"""Where a trained policy's chunks go wrong, open loop, on its held-out episodes: for each
stored frame the policy's teacher-forced greedy ids (one forward pass, the demonstration's
earlier tokens in the answer) decoded by the policy's M²Tok, against the demonstration's
chunk in the run's target representation (`a[t:t+k] − qpos[t]` by default) and against
the tokenizer's own reconstruction of it (the demonstration's ids decoded). RMS over the
arm joints (rad), token accuracy, per 40-tick phase of the episode. Where the policy's
error equals the tokenizer's, the tokens are right and the limit is the tokenizer; where
it is larger, the policy.

`--free N` adds, for every N-th sample, the policy decoding freely (greedy, each choice fed
back as the runtime decodes: `VLAReference.step`): teacher forcing hides an early wrong
choice that conditions every later one of the chunk, a closed loop does not.

usage: python -m vla.chunk_error MODEL_DIR RUN_JSON [--text-bin BIN] [--phase 40] [--free N]
       (MODEL_DIR: vla.train's model/ export; RUN_JSON: its run.json, for the held-out episodes)
"""
import argparse
import json
from pathlib import Path

import numpy as np
import torch

from vla.episodes import read_source
from vla.lerobot_episodes import run_sources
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
    ap.add_argument("--free", type=int, default=0, metavar="N",
                    help="also decode every N-th sample freely (greedy, choices fed back)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    run = json.loads(a.run.read_text())
    # run.json paths are relative to where vla.train ran (tools/ in train_policy.sh).
    paths = run_sources(run, "val_episodes", Path(__file__).resolve().parents[1])
    frames_every = run.get("frames_every", 1)
    if not paths:
        raise SystemExit("chunk_error: the run held out no episodes")
    ref = load_dir(a.model)
    frame_hw = tuple(int(v) for v in run.get("frame", "480x640").split("x"))
    text_of = text_ids(a.model / "tokenizer.json", a.text_bin)
    targets = run.get("targets", "to_qpos")
    data = build_samples(ref, paths, frame_hw, text_of, targets, frames_every)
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
    episodes = {str(p): read_source(p, frame_hw, k, frames_every) for p in paths}
    demo = data["deltas"].numpy()  # the targets in the run's representation, before the tokenizer
    ticks = np.array([t for _, t in data["where"]])
    rms = lambda x, s: float(np.sqrt(((x[s][..., ARM] - demo[s][..., ARM]) ** 2).mean()))
    free = np.zeros(len(ticks), bool)
    free_chunks, free_ids = np.zeros_like(demo), torch.zeros_like(true)
    if a.free:
        free[::a.free] = True
        for i in np.nonzero(free)[0]:
            p, t = data["where"][i]
            ep = episodes[p]
            out = ref.step(data["frames"][i].numpy(), ep.qpos[t], text_of(ep.instruction))
            free_chunks[i], free_ids[i] = out["deltas"], torch.from_numpy(out["action_ids"]).view(true.shape[1:])
    print(f"{len(ticks)} held-out samples from {len(paths)} episodes" + (f", {free.sum()} decoded freely" if a.free else ""))
    head = "| ticks | samples | token accuracy | policy RMS (rad) | tokenizer RMS (rad) |"
    head += " free-running accuracy | free-running RMS (rad) |" if a.free else ""
    print(head + "\n" + "|---" * (head.count("|") - 1) + "|")

    def row(name, s):
        acc = (chosen[s] == true[s]).float().mean().item()
        line = f"| {name} | {s.sum()} | {acc:.3f} | {rms(policy, s):.4f} | {rms(tokenizer, s):.4f} |"
        f = s & free
        if a.free and f.any():
            line += f" {(free_ids[f] == true[f]).float().mean().item():.3f} | {rms(free_chunks, f):.4f} |"
        elif a.free:
            line += " – | – |"
        print(line)

    for lo in range(0, int(ticks.max()) + 1, a.phase):
        s = (ticks >= lo) & (ticks < lo + a.phase)
        if s.any():
            row(f"{lo}–{lo + a.phase - 1}", s)
    row("all", np.ones(len(ticks), bool))


if __name__ == "__main__":
    main()
