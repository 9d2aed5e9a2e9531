#!/usr/bin/env python3
"""Teaches a VLA init's vision tower to see where the cube is, before the VLA is trained:
a stand-in for the pretrained SigLIP a real VLA starts from (none can be downloaded here),
and a deviation from training everything from scratch, labelled so wherever it is used.

The tower's features as the policy uses them (`tower_features`: the embeddings and all
layers but the last, SPEC's `hidden_states[-2]`) feed a regression head (a per-token
linear map to 8 values, then one linear map of all tokens to (x, y)); the head is thrown
away, the tower's trained layers are written into a copy of the init. Frames and labels
come from `sim/cube_frames.py` (the scene at its start, the cube's table position); the
last `--val` fraction of them is held out and its RMS position error (mm) reported. The
frames go through the trainer's own pixel path (`vla.train.pixels`, random shifts of up to
SHIFT px as the VLA sees them).

usage: python -m vla.pretrain_vision --init DIR --frames cube.npz --out DIR [--steps 1000]
       [--batch 32] [--lr 1e-3] [--threads 2] [--seed 0]
"""
import argparse
import json
import math
import shutil
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from vla.reference import load_dir, tower_features
from vla.train import pixels


class CubeProbe(nn.Module):
    """The tower's policy features → the cube's (x, y), normalised."""

    def __init__(self, vision, tokens):
        super().__init__()
        self.vision = vision
        width = vision.config.hidden_size
        self.per_token = nn.Linear(width, 8)
        self.head = nn.Linear(tokens * 8, 2)

    def forward(self, pix):
        return self.head(self.per_token(tower_features(self.vision, pix)).flatten(1))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--init", type=Path, required=True)
    ap.add_argument("--frames", type=Path, required=True, help="sim/cube_frames.py output")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--val", type=float, default=0.1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.manual_seed(a.seed)
    torch.set_num_threads(a.threads)
    ref = load_dir(a.init)
    data = np.load(a.frames)
    frames, xy = torch.from_numpy(data["frames"]), torch.from_numpy(data["xy"])
    size = ref.vision.config.image_size
    if frames.ndim != 4 or tuple(frames.shape[1:]) != (size, size, 3):
        raise SystemExit(f"pretrain_vision: frames are {list(frames.shape)}, the tower takes [N, {size}, {size}, 3]")
    n_val = max(1, int(round(a.val * len(frames))))
    tr, va = slice(0, len(frames) - n_val), slice(len(frames) - n_val, len(frames))
    mu, sd = xy[tr].mean(0), xy[tr].std(0)
    tokens = (size // ref.vision.config.patch_size) ** 2
    model = CubeProbe(ref.vision, tokens)
    vm = getattr(ref.vision, "vision_model", ref.vision)
    for p in ref.vision.parameters():
        p.requires_grad_(False)
    trained = list(vm.embeddings.parameters()) + list(vm.encoder.layers[:-1].parameters())
    for p in trained:
        p.requires_grad_(True)
    params = trained + list(model.per_token.parameters()) + list(model.head.parameters())
    opt = torch.optim.AdamW(params, lr=a.lr, weight_decay=0.01)
    rng = np.random.default_rng(a.seed)
    n_train = tr.stop

    def held_out_mm():
        model.eval()
        with torch.no_grad():
            p = torch.cat([model(pixels(frames[va][i:i + 64], ref.mean, ref.std)) for i in range(0, n_val, 64)])
        model.train()
        return float(((p * sd + mu - xy[va]) ** 2).sum(1).mean().sqrt() * 1000)

    log, t0 = [{"step": 0, "held_out_rms_mm": round(held_out_mm(), 2)}], time.time()
    print(f"pretrain_vision: {n_train} training / {n_val} held-out positions; before: {log[0]['held_out_rms_mm']} mm",
          flush=True)
    warmup = max(1, a.steps // 20)
    for step in range(a.steps):
        lr = a.lr * min(1.0, (step + 1) / warmup) * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / a.steps)))
        for g in opt.param_groups:
            g["lr"] = lr
        idx = torch.from_numpy(rng.integers(0, n_train, a.batch))
        pix = pixels(frames[idx], ref.mean, ref.std, shift_seeds=rng.integers(0, 2**31, a.batch))
        loss = F.mse_loss(model(pix), (xy[idx] - mu) / sd)
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if (step + 1) % max(1, a.steps // 5) == 0 or step + 1 == a.steps:
            log.append({"step": step + 1, "loss": round(loss.item(), 5), "held_out_rms_mm": round(held_out_mm(), 2),
                        "s": round(time.time() - t0)})
            print(f"pretrain_vision: step {step + 1} loss {loss.item():.4f} held-out RMS "
                  f"{log[-1]['held_out_rms_mm']} mm ({log[-1]['s']} s)", flush=True)
    if a.out.exists():
        shutil.rmtree(a.out)
    shutil.copytree(a.init, a.out)
    ref.vision.save_pretrained(a.out / "vision")
    (a.out / "pretrain_vision.json").write_text(json.dumps({
        "frames": str(a.frames), "train_positions": n_train, "val_positions": n_val, "steps": a.steps,
        "batch": a.batch, "lr": a.lr, "seed": a.seed, "log": log}, indent=1))
    print(f"pretrain_vision: tower written into {a.out} (a copy of {a.init})")


if __name__ == "__main__":
    main()
