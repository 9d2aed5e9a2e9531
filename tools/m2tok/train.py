#!/usr/bin/env python3
"""Train M²Tok on action chunks, as the released recipe does.

Loss = MSE(reconstruction) + VQ loss (0.25·commitment + 1.0·codebook); AdamW (lr 5e-5,
weight decay 0.01), gradient clipping at 1.0, fp32. Runs unchanged on one process or
under `torchrun --nproc_per_node N` with DistributedDataParallel (gloo on CPU, nccl on
GPUs); each step takes the same global batch whatever N is, so curves are comparable.

Data: a `.npy` of absolute bimanual chunks [N, T, 14] (left 7 then right 7); each arm
becomes in-chunk deltas and one training sample.

The same loop trains the learned baselines of SPEC §3 (`--model vqbet|vqvla`, see
`m2tok.vq_baselines`) and the paper's ablations (`--config '{"quant_heads": 1}'`,
`--config '{"shared_codebook": true}'`), so every row of the reconstruction table sees
the same data, batches and step budget.

Beyond the released recipe, each labelled a deviation where it is used: `--schedule cosine`
(linear warm-up over 5 % of the steps, then cosine decay to 0; the released recipe keeps
the learning rate constant), `--codebook-restart` (see `restart_codes`), `--anchor-noise`
(chunks relative to a perturbed anchor: the correcting chunks a closed-loop policy asks
for once the arm is off the demonstrated path). `--val FILE`
evaluates the held-out chunks every `--val-every` steps (reconstruction MSE, codes in use
and codebook perplexity per head over the whole split) and `--patience K` stops once K
evaluations in a row have not improved the best validation loss (the checkpoint kept is
the best one).

usage: python -m m2tok.train --data chunks.npy --out runs/x [--model m2tok] [--batch 1024]
       [--epochs 200] [--steps S] [--seed 42] [--tiny] [--config JSON] [--log-every 10]
       [--schedule constant|cosine] [--val val.npy --val-every 100 --patience 0]
writes OUT/{log.jsonl, checkpoint.pt, model.json, m2tok.safetensors (or model.safetensors)}
"""
import argparse
import json
import math
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch.nn.parallel import DistributedDataParallel as DDP
from tqdm import tqdm

from m2tok.export import export
from m2tok.model import M2Tok, M2TokConfig, to_deltas
from m2tok.vq_baselines import VqBet, VqBetConfig, VqVla, VqVlaConfig

TINY = dict(hidden=32, quant_dims=[32, 64, 64], post_quant_dims=[64, 64, 32], codes=16)


def arm_samples(chunks, action_dim=7, in_chunk=True):
    """[N, T, 2A] → [2N, T, A] per-arm samples (left arms, then right arms): absolute
    chunks made in-chunk deltas (`in_chunk`), or taken as they are: chunks already relative
    to the measured joints (`m2tok.data --to-qpos`) or absolute joint targets."""
    x = torch.from_numpy(np.ascontiguousarray(chunks, dtype=np.float32))
    f = to_deltas if in_chunk else (lambda v: v)
    return torch.cat([f(x[..., :action_dim]), f(x[..., action_dim:2 * action_dim])], 0)


MODELS = {"m2tok": (M2Tok, M2TokConfig), "vqbet": (VqBet, VqBetConfig), "vqvla": (VqVla, VqVlaConfig)}


def build_model(kind, overrides):
    """(model, config) of a tokenizer kind with config overrides (a dict)."""
    cls, cfg_cls = MODELS[kind]
    cfg = cfg_cls(**overrides)
    return cls(cfg), cfg


def id_groups(kind, cfg):
    """How many codebooks an id position can come from (heads or RVQ layers); ids of
    group g are offset by g·codes."""
    return cfg.quant_heads if kind == "m2tok" else cfg.rvq_layers


def load_trained(run_dir):
    """A trained tokenizer from a run directory (model.json + checkpoint.pt), in eval mode."""
    meta = json.loads((Path(run_dir) / "model.json").read_text())
    model, cfg = build_model(meta["model"], meta["config"])
    model.load_state_dict(torch.load(Path(run_dir) / "checkpoint.pt", map_location="cpu", weights_only=True))
    return model.eval(), meta


def lr_factor(schedule, step, total):
    """Learning-rate multiplier at `step` (1-based) of `total`: constant (the released
    recipe), or linear warm-up over 5 % of the steps then cosine decay to 0."""
    if schedule == "constant":
        return 1.0
    warm = max(1, int(0.05 * total))
    if step <= warm:
        return step / warm
    return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total - warm))))


@torch.no_grad()
def evaluate(model, x, groups, codes, batch=4096):
    """Held-out reconstruction MSE, and per head the codes used and the perplexity
    (exp of the entropy of code frequencies) over all of `x`."""
    model.eval()
    se, n = 0.0, 0
    counts = torch.zeros(groups, codes)
    for i in range(0, len(x), batch):
        xb = x[i:i + batch]
        recon, ids, _ = model(xb)
        se += F.mse_loss(recon, xb, reduction="sum").item()
        n += xb.numel()
        flat = ids.reshape(-1, groups) - torch.arange(groups) * codes
        for h in range(groups):
            counts[h] += torch.bincount(flat[:, h], minlength=codes).float()
    model.train()
    p = counts / counts.sum(1, keepdim=True).clamp_min(1)
    ent = -(p * p.clamp_min(1e-12).log()).sum(1)
    return {"val_recon": se / max(1, n), "val_codes_used": (counts > 0).sum(1).int().tolist(),
            "val_perplexity": [round(v, 2) for v in ent.exp().tolist()]}


def global_batches(n, batch, seed, epoch):
    """The global batches of one epoch: a seeded permutation cut into full batches."""
    g = torch.Generator().manual_seed(seed * 1000 + epoch)
    perm = torch.randperm(n, generator=g)
    return [perm[i:i + batch] for i in range(0, n - batch + 1, batch)]


def start_processes(threads, batch):
    """This process's rank and the number of processes (torchrun's, or one), with the
    thread count set and the global batch checked to split evenly."""
    rank, world = setup_distributed()
    if threads:
        torch.set_num_threads(threads)
    if batch % world:
        raise SystemExit(f"global batch {batch} is not divisible by {world} processes")
    return rank, world


def setup_distributed():
    if "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend)
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--model", choices=sorted(MODELS), default="m2tok")
    ap.add_argument("--batch", type=int, default=1024, help="global batch (split across processes)")
    ap.add_argument("--epochs", type=int, default=200)
    ap.add_argument("--steps", type=int, default=0, help="stop after this many steps (0: all epochs)")
    ap.add_argument("--seed", type=int, default=42)
    ap.add_argument("--lr", type=float, default=5e-5)
    ap.add_argument("--tiny", action="store_true", help="narrow widths for tests")
    ap.add_argument("--config", type=str, default="", help="JSON overrides of the model's config fields")
    ap.add_argument("--codebook-restart", type=int, default=0, metavar="STEPS",
                    help="M²Tok only, not the released recipe: re-seed codes unused for STEPS steps "
                         "from the batch (0: off, as released)")
    ap.add_argument("--representation", choices=["in_chunk", "to_qpos", "absolute"], default="in_chunk",
                    help="in_chunk: a[t+i] − a[t] (released); to_qpos: chunks from m2tok.data --to-qpos, "
                         "a[t+i] − qpos[t] (what the runtime's qpos_now anchor reproduces on a lagging arm); "
                         "absolute: m2tok.data's plain chunks a[t+i] (a deviation, served with the runtime's "
                         "anchor none: the policy names joint targets, not steps from where the arm is)")
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--schedule", choices=["constant", "cosine"], default="constant",
                    help="learning rate over the steps (cosine: a deviation from the released recipe)")
    ap.add_argument("--val", type=Path, help="held-out chunks (m2tok.data's val.npy) evaluated every --val-every steps")
    ap.add_argument("--val-every", type=int, default=100)
    ap.add_argument("--anchor-noise", type=float, default=0.0, metavar="RAD",
                    help="deviation (to_qpos only): add one N(0, RAD²) offset per joint to every step of each "
                         "training sample, as if the arm stood off its demonstrated pose, so the tokenizer "
                         "learns the correcting chunks a policy asks for")
    ap.add_argument("--patience", type=int, default=0,
                    help="stop after this many evaluations without a better validation loss (0: never)")
    ap.add_argument("--threads", type=int, default=0)
    a = ap.parse_args()

    rank, world = start_processes(a.threads, a.batch)
    torch.manual_seed(a.seed)  # same initial weights on every rank
    if a.model != "m2tok" and world > 1:
        raise SystemExit("the RVQ baselines update codebooks by EMA per process; train them on one process")
    overrides = dict(TINY) if a.tiny and a.model == "m2tok" else {}
    overrides.update(json.loads(a.config) if a.config else {})
    model, cfg = build_model(a.model, overrides)
    groups = id_groups(a.model, cfg)
    if a.anchor_noise and a.representation != "to_qpos":
        raise SystemExit("--anchor-noise applies to --representation to_qpos")
    if a.codebook_restart and (a.model != "m2tok" or world > 1):
        raise SystemExit("--codebook-restart applies to M²Tok on one process")
    idle = torch.zeros(len(model.quantizer.codebooks), cfg.codes) if a.codebook_restart else None
    net = DDP(model) if world > 1 else model
    opt = torch.optim.AdamW(model.parameters(), lr=a.lr, weight_decay=0.01)

    samples = arm_samples(np.load(a.data), cfg.action_dim, a.representation == "in_chunk")
    val = arm_samples(np.load(a.val), cfg.action_dim, a.representation == "in_chunk") if a.val else None
    if val is not None and not len(val):
        raise SystemExit(f"{a.val}: no validation chunks")
    best, stale, stopped = float("inf"), 0, False
    local = a.batch // world
    a.out.mkdir(parents=True, exist_ok=True)
    if rank == 0:
        (a.out / "model.json").write_text(json.dumps({"model": a.model, "config": asdict(cfg), "lr": a.lr,
                                                      "batch": a.batch, "seed": a.seed,
                                                      "codebook_restart": a.codebook_restart,
                                                      "representation": a.representation,
                                                      "schedule": a.schedule,
                                                      "anchor_noise": a.anchor_noise}, indent=1))
    log = []
    step = 0
    total = a.steps or a.epochs * (len(samples) // a.batch)
    bar = tqdm(total=total, disable=rank != 0, dynamic_ncols=True)
    t0 = time.time()
    for epoch in range(a.epochs):
        for gb in global_batches(len(samples), a.batch, a.seed, epoch):
            for g in opt.param_groups:
                g["lr"] = a.lr * lr_factor(a.schedule, step + 1, total)
            x = samples[gb[rank * local:(rank + 1) * local]]
            if a.anchor_noise:
                # Same offset on every step of a sample: a chunk whose anchor is off.
                x = x + a.anchor_noise * torch.randn(x.shape[0], 1, x.shape[2])
            recon, ids, vq = net(x)
            rec = F.mse_loss(recon, x)
            loss = rec + vq
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            restarted = model.quantizer.restart_codes(ids, idle, a.codebook_restart) if idle is not None else 0
            step += 1
            # Global-batch figures: mean loss, and codes used per head across all ranks.
            stats = torch.tensor([loss.item(), rec.item(), vq.item()])
            used = torch.zeros(groups, cfg.codes)
            flat = (ids.reshape(-1, groups) - torch.arange(groups) * cfg.codes)
            for h in range(groups):
                used[h, flat[:, h].unique()] = 1
            if world > 1:
                dist.all_reduce(stats)
                stats /= world
                dist.all_reduce(used, op=dist.ReduceOp.MAX)
            codes_used = used.sum(1).int().tolist()
            usage = (used.sum(1) / cfg.codes).tolist()
            entry = {"step": step, "epoch": epoch, "loss": stats[0].item(), "recon": stats[1].item(),
                     "vq": stats[2].item(), "usage": usage, "codes_used": codes_used,
                     "restarted": restarted}
            if val is not None and (step % a.val_every == 0 or step == total):
                entry.update(evaluate(model, val, groups, cfg.codes))
                if entry["val_recon"] < best:
                    best, stale = entry["val_recon"], 0
                    if rank == 0:
                        torch.save(model.state_dict(), a.out / "best.pt")
                else:
                    stale += 1
                    stopped = a.patience > 0 and stale >= a.patience
            log.append(entry)
            if rank == 0:
                bar.update(1)
                # Codes of each head used in this global batch (of cfg.codes).
                bar.set_postfix(loss=f"{entry['loss']:.5f}", codes="/".join(str(c) for c in codes_used))
                if step % a.log_every == 0 or step == total:
                    with open(a.out / "log.jsonl", "w") as f:
                        f.write("".join(json.dumps(e) + "\n" for e in log))
            if step >= total or stopped:
                break
        if step >= total or stopped:
            break
        if rank == 0:
            torch.save(model.state_dict(), a.out / "checkpoint.pt")
    if rank == 0:
        bar.close()
        with open(a.out / "log.jsonl", "w") as f:
            f.write("".join(json.dumps(e) + "\n" for e in log))
        if val is not None:
            # Keep the best validation checkpoint, not the last one.
            model.load_state_dict(torch.load(a.out / "best.pt", map_location="cpu", weights_only=True))
            print(f"best validation reconstruction MSE {best:.6g}" + (f"; stopped early at step {step}" if stopped else ""))
        torch.save(model.state_dict(), a.out / "checkpoint.pt")
        name = "m2tok.safetensors" if a.model == "m2tok" else "model.safetensors"
        export(model.state_dict(), a.out / name,
               heads=cfg.quant_heads if a.model == "m2tok" and cfg.shared_codebook else None)
        print(f"trained {step} steps in {time.time() - t0:.1f} s; final loss {log[-1]['loss']:.6f}; "
              f"checkpoint {a.out / 'checkpoint.pt'}, export {a.out / name}")
    if world > 1:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
