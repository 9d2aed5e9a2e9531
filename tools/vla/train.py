#!/usr/bin/env python3
"""Trains the VLA the Rust runtime serves: transformers' `Qwen2ForCausalLM` +
`SiglipVisionModel` + the two projectors, with a frozen M²Tok turning each action chunk into
its codes, on demonstration episodes (`vla.episodes`).

Every sample is what the daemon would see and do: the top frame resized exactly as the
runtime does (PIL bicubic to the tower's size, ×1/255, (x − mean)/std), then a random shift
(pad 4 px by edge replication, crop back; training only, DrQ's augmentation), the prompt of
SPEC §2 with the instruction's ids and the binned joint state, and the answer
[<soa> a(h0) … a(h7) <eoa>] per latent step and arm, each action token's input embedding
the conversion module applied to its normalised code. The loss is the cross-entropy at each
action slot over **that head's codes only** (the restriction the runtime decodes with); the
specials are forced, so they carry no loss. Targets: the M²Tok ids, per arm, of the
commanded joints `a[t..t+k]` minus the joints measured at the sample's step (`--targets
to_qpos`, default): what the runtime's anchor (`qpos_now + deltas`) must reproduce. The
released in-chunk deltas (`a[t..t+k] − a[t]`, `--targets in_chunk`) re-anchor every chunk
at a measured position that lags the commands: replayed that way, exact demonstrations fail
TransferCube 10 of 10 times here, against 10 of 10 successes with `to_qpos`. `--targets
absolute` (a deviation, with a tokenizer trained on `--representation absolute`) makes the
chunk the commanded joints themselves, exported with the runtime's anchor `none`: a policy
that reads its joints poorly then names where the arm should be instead of a step from
wherever it stands, the way ACT's and Diffusion Policy's joint targets work.

AdamW with linear warm-up then cosine decay, gradient clipping at 1.0, validation on whole
held-out episodes, a progress bar with loss and token accuracy, `checkpoint.pt` every
`--ckpt-every` steps (`--resume` continues from it), and at the end `model/` in the layout
`vla.make_tiny` writes, which `m2tok-model convert` turns into a model file.

Runs on the CPU, on CUDA when present, and under `torchrun` (DistributedDataParallel: each
process takes its slice of the same global batches, so results do not depend on the number
of processes; `vla.test_train` checks two gloo processes against one).

usage: python -m vla.train --init DIR --data EP.hdf5 [EP.hdf5 ...] --out RUN
       [--frame 480x640] [--steps 1000] [--batch 16] [--lr 3e-4] [--val 0.1] [--seed 0]
"""
import argparse
import json
import math
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch.nn.parallel import DistributedDataParallel as DDP
from tqdm import tqdm

from m2tok.train import global_batches, start_processes
from vla.episodes import read_source, samples, split_by_episode
from vla.lerobot_episodes import expand_sources
from vla.reference import load_dir, parallel_mask, pil_bicubic, state_bins, tower_features

SHIFT = 4  # pixels of random shift (each side)


def state_basis(bins, lo, hi, octaves):
    """[bins, 2 + 2·octaves] features of each state bin's centre value v: 1, u and sin/cos(π·2^i·u)
    for i < octaves, u = v rescaled to [−1, 1] (over [−3, 3] rad and 8 octaves the finest
    period is 4 bins)."""
    centres = lo + (torch.arange(bins, dtype=torch.float64) + 0.5) * (hi - lo) / bins
    u = (2 * centres - (lo + hi)) / (hi - lo)
    feats = [torch.ones_like(u), u]
    for i in range(octaves):
        feats += [torch.sin(math.pi * 2 ** i * u), torch.cos(math.pi * 2 ** i * u)]
    return torch.stack(feats, 1).float()


class SmoothStateRows(nn.Module):
    """The state tokens' embedding rows as a linear function of their bin's joint value
    (`state_basis`), trained in place of free rows; `vla.train --state-embed smooth`, a
    deviation from the released recipe, which learns one free row per bin.

    Free rows are learnt only for the bins the demonstrations visit, so a state off their
    path reads as an untrained random row (in closed loop 81 % of one wrist's observations
    fell in a bin no joint visited in training): here a bin's row follows from its value,
    neighbours stay alike, and an unvisited bin reads as a joint value between, or just past,
    the visited ones. The runtime is unchanged: export writes the rows into the embedding
    table. Initialised to the least-squares fit of the current rows, weighted by how often
    training visits each bin."""

    def __init__(self, rows, counts, lo, hi, octaves):
        super().__init__()
        basis = state_basis(rows.shape[0], lo, hi, octaves)
        self.register_buffer("basis", basis, persistent=False)
        w = (counts.double() + 1e-3).sqrt()[:, None]
        ridge = 1e-4 * torch.eye(basis.shape[1], dtype=torch.float64)
        a = (basis.double() * w)
        fit = torch.linalg.solve(a.T @ a + ridge, a.T @ (rows.double() * w))  # [features, hidden]
        self.proj = nn.Parameter(fit.T.float().contiguous())

    def forward(self):
        return self.basis @ self.proj.T  # [bins, hidden]


class TrainableVLA(nn.Module):
    """The reference policy's modules, as one trainable module (M²Tok frozen); with
    `state_counts` (visits per state bin in training), the state rows are `SmoothStateRows`."""

    def __init__(self, ref, state_counts=None, octaves=8):
        super().__init__()
        self.lm, self.vision = ref.lm, ref.vision
        self.image_projector, self.action_projector = ref.image_projector, ref.action_projector
        self.ref = ref
        for p in ref.m2tok.parameters():
            p.requires_grad_(False)
        # The runtime keeps the tower up to its last layer (`hidden_states[-2]`): the last
        # layer, the post-norm and the pooling head get no gradient and stay as loaded.
        vm = getattr(ref.vision, "vision_model", ref.vision)
        for p in ref.vision.parameters():
            p.requires_grad_(False)
        for p in list(vm.embeddings.parameters()) + list(vm.encoder.layers[:-1].parameters()):
            p.requires_grad_(True)
        self.register_buffer("codebooks", ref.codebooks.clone(), persistent=False)  # [h, N, d]
        self.heads, self.codes, self.steps = ref.heads, ref.codes, ref.latent_steps
        self.parallel = ref.decode == "parallel"
        self.smooth = None
        if state_counts is not None:
            sb, nb = ref.t.state_base, ref.t.state_bins
            rows = self.lm.get_input_embeddings().weight.detach()[sb:sb + nb]
            self.smooth = SmoothStateRows(rows, state_counts, *ref.state_range, octaves)

    def embed_prompt(self, prompt):
        """Prompt ids → input rows, the state tokens' from `smooth` where it is on."""
        x = self.lm.get_input_embeddings()(prompt)
        if self.smooth is None:
            return x
        rel = prompt - self.ref.t.state_base
        is_state = (rel >= 0) & (rel < self.ref.t.state_bins)
        return torch.where(is_state[..., None], self.smooth()[rel.clamp(0, self.ref.t.state_bins - 1)], x)

    @torch.no_grad()
    def bake_state_rows(self):
        """Writes the smooth state rows into the embedding table (what export saves and the
        runtime reads)."""
        if self.smooth is not None:
            sb, nb = self.ref.t.state_base, self.ref.t.state_bins
            self.lm.get_input_embeddings().weight[sb:sb + nb] = self.smooth().to(self.lm.dtype)

    def forward(self, pix, prompt, mask, img_at, ids, choices=False, inputs=None):
        """pix [B, 3, S, S], prompt/mask [B, P], ids [B, 2, R·h] (offset by head·codes) →
        (mean loss, correct slots, slots); with `choices`, also the teacher-forced greedy
        ids [B, 2, R·h] (offset by head·codes, as `ids`). `inputs` (as `ids`; default `ids`)
        are the codes fed back in the answer, `ids` the targets: `corrupt_codes` makes them
        differ in training."""
        t, h, n = self.ref.t, self.heads, self.codes
        b = pix.shape[0]
        embed = self.lm.get_input_embeddings()
        img = self.image_projector(tower_features(self.vision, pix))  # [B, tokens, H]
        x = self.embed_prompt(prompt)
        x = torch.cat([x[:, :img_at], img, x[:, img_at + img.shape[1]:]], 1)
        # Answer: per arm and latent step, <soa> then the step's h codes then <eoa>.
        local = ids.view(b, 2, self.steps, h) - torch.arange(h, device=ids.device) * n
        fed = local if inputs is None else inputs.view(b, 2, self.steps, h) - torch.arange(h, device=ids.device) * n
        if self.parallel:  # parallel decoding feeds nothing back: zero inputs
            acts = x.new_zeros(b, 2, self.steps, h, x.shape[-1])
        else:
            codes = self.codebooks[torch.arange(h, device=ids.device), fed]  # [B, 2, R, h, d]
            acts = self.action_projector(codes)  # [B, 2, R, h, H]
        soa = embed(torch.tensor([t.left_soa, t.right_soa], device=ids.device))  # [2, H]
        eoa = embed(torch.tensor([t.left_eoa, t.right_eoa], device=ids.device))
        hid = acts.shape[-1]
        soa = soa[None, :, None, None].expand(b, 2, self.steps, 1, hid)
        eoa = eoa[None, :, None, None].expand(b, 2, self.steps, 1, hid)
        answer = torch.cat([soa, acts, eoa], 3).reshape(b, -1, hid)  # groups of h + 2
        x = torch.cat([x, answer], 1)
        full_mask = torch.cat([mask, torch.ones(b, answer.shape[1], dtype=mask.dtype, device=mask.device)], 1)
        p0 = prompt.shape[1]
        if self.parallel:
            full_mask = parallel_mask(full_mask, p0 + 1, x.dtype)
        hidden = self.lm.model(inputs_embeds=x, attention_mask=full_mask).last_hidden_state
        # Autoregressive: the state before action slot i of a group is at the group's offset
        # + i (the <soa> or the previous code); parallel: the slot's own state (offset +
        # 1 + i). Only that head's rows of the output matrix are eligible.
        g = torch.arange(2 * self.steps, device=ids.device)[:, None] * (h + 2)
        before = p0 + g + int(self.parallel) + torch.arange(h, device=ids.device)[None]  # [groups, h]
        hsel = hidden[:, before.flatten()].view(b, 2 * self.steps, h, hid)
        lo = t.act_base
        w = self.lm.lm_head.weight[lo:lo + h * n].view(h, n, hid)
        logits = torch.einsum("bghd,hcd->bghc", hsel, w)
        target = local.reshape(b, 2 * self.steps, h)
        loss = F.cross_entropy(logits.reshape(-1, n).float(), target.reshape(-1))
        correct = (logits.argmax(-1) == target).sum()
        if choices:
            chosen = logits.argmax(-1) + torch.arange(h, device=ids.device) * n  # [B, groups, h]
            return loss, correct, target.numel(), chosen.reshape(ids.shape)
        return loss, correct, target.numel()


def corrupt_codes(ids, heads, codes, p, seeds):
    """ids [B, 2, R·h] (offset by head·codes, latent step first) → a copy in which each code
    is replaced, with probability `p`, by a code of the same head drawn uniformly; the draws
    of sample i come from `seeds[i]` alone (so any split of a batch draws the same).

    Fed back as the answer's inputs while the targets stay the true codes, this teaches the
    policy to choose from the observation rather than from the chunk's earlier codes: under
    pure teacher forcing it learns to continue them, and decoding freely one wrong early
    choice then carries into the rest of the chunk (`vla.chunk_error --free`)."""
    if p <= 0:
        return ids
    shape = ids.shape[1:]
    head = torch.arange(shape[-1]) % heads
    out = ids.clone()
    for i, seed in enumerate(seeds):
        g = torch.Generator().manual_seed(int(seed))
        hit = torch.rand(shape, generator=g) < p
        draw = head * codes + torch.randint(0, codes, shape, generator=g)
        out[i] = torch.where(hit, draw.to(ids.dtype), ids[i].cpu()).to(ids.device)
    return out


def mix_codes(ids, chosen, p, seeds):
    """ids, chosen [B, 2, R·h] → per slot `chosen` with probability `p`, else `ids`; the draws
    of sample i from `seeds[i]` alone. With `chosen` the policy's own teacher-forced choices
    (a no-grad pass first), this is parallel scheduled sampling (Duckworth et al. 2019): the
    answer it learns from holds the kind of wrong codes it makes itself, which random codes
    (`corrupt_codes`) do not."""
    if p <= 0:
        return ids
    out = ids.clone()
    for i, seed in enumerate(seeds):
        g = torch.Generator().manual_seed(int(seed))
        hit = (torch.rand(ids.shape[1:], generator=g) < p).to(ids.device)
        out[i] = torch.where(hit, chosen[i], ids[i])
    return out


def text_ids(tokenizer_path, text_bin):
    """Instruction text → ids exactly as the daemon tokenizes it: the runtime's own
    tokenizer (`m2tok-text`), called once per distinct instruction."""
    cache = {}

    def ids(text):
        if text not in cache:
            r = subprocess.run([str(text_bin), str(tokenizer_path)], input=text.replace("\n", "\\n") + "\n",
                               capture_output=True, text=True)
            if r.returncode:
                raise SystemExit(f"m2tok-text failed on {text!r}: {r.stderr.strip()}")
            cache[text] = json.loads(r.stdout.splitlines()[0])
        return cache[text]

    return ids


def build_samples(ref, paths, frame_hw, text_of, targets="to_qpos", frames_every=1):
    """Everything a step needs that does not change between epochs: the resized u8 frames,
    the prompts and masks, and the M²Tok ids of every sample of `paths` (HDF5 files or
    LeRobot episodes, of which every `frames_every`-th step's frame is a sample)."""
    cfg = ref.vision.config
    k = ref.m2tok.config.chunk_len
    frames, prompts, masks, chunks, qpos, where = [], [], [], [], [], []
    img_at = None
    for p in paths:
        ep = read_source(p, frame_hw, k, frames_every)
        words = text_of(ep.instruction)
        for i, t in samples(ep, k):
            frames.append(pil_bicubic(ep.frames[i], cfg.image_size))
            # The prompt up to <eoi>; the answer (from the first <soa>) is built per batch.
            ids, at, mask = ref.prompt_ids(words, ep.qpos[t])
            img_at = at
            prompts.append(ids)
            masks.append(mask)
            # to_qpos: what qpos_now + deltas must give on the robot, whose measured joints
            # lag the commands; in_chunk: a[t+i] − a[t] (the released representation);
            # absolute: the commands themselves (served with anchor none).
            base = {"to_qpos": ep.qpos[t], "in_chunk": ep.action[t], "absolute": 0}[targets]
            chunks.append(ep.action[t:t + k] - base)
            qpos.append(ep.qpos[t])
            where.append((str(p), t))
    if not frames:
        raise SystemExit("no samples: no stored frame starts a whole chunk")
    deltas = torch.from_numpy(np.stack(chunks))  # [N, k, 14]
    return {"frames": torch.from_numpy(np.stack(frames)), "prompt": torch.tensor(prompts),
            "mask": torch.tensor(masks), "ids": encode_chunks(ref, deltas), "img_at": img_at, "where": where,
            "qpos": torch.from_numpy(np.stack(qpos)), "deltas": deltas}


# The runtime anchor each target representation is served with.
ANCHOR_OF = {"to_qpos": "qpos_now", "in_chunk": "qpos_now", "absolute": "none"}


def check_representation(m2tok_file, targets):
    """Refuses targets the tokenizer was not trained on: its run's model.json (beside the
    weights, where m2tok.train wrote it) names the representation; a bare file passes."""
    meta = Path(m2tok_file).with_name("model.json")
    if not meta.exists():
        return
    trained = json.loads(meta.read_text()).get("representation", "in_chunk")
    if trained != targets:
        raise SystemExit(f"{m2tok_file}: the tokenizer was trained on {trained} chunks, not --targets {targets}")


@torch.no_grad()
def encode_chunks(ref, deltas):
    """[N, k, 14] chunks → the M²Tok ids [N, 2, R·h] (offset by head·codes), per arm."""
    ids = [torch.cat([ref.m2tok.encode(deltas[i:i + 256, :, arm]) for i in range(0, len(deltas), 256)])
           for arm in (slice(0, 7), slice(7, 14))]
    return torch.stack(ids, 1)


def perturb_state(ref, prompt, qpos, deltas, sigma, seeds):
    """One N(0, σ²) rad offset per joint, on half the samples, on the state the prompt shows, and the
    target chunk re-anchored at it (a[t..t+k] − (qpos + δ), encoded again): the sample a
    policy sees when its arm is δ off the demonstrated path, with the answer that goes back
    to it. `vla.train --state-noise`, a deviation from training on the demonstrations' own
    states (the tokenizer's `--anchor-noise` is the same offset): in closed loop the arm
    lagged the demonstration by 0.3–0.5 rad within 30 ticks and the policy, which had only
    seen states on the path (DART's 0.02 rad aside), went on from the lag instead of
    correcting it. The frame still shows the arm where it was; the draws of sample i come
    from `seeds[i]` alone. → (prompt, target ids, the offsets [B, 14])."""
    def draw(seed):  # half the samples stay on the path, so its precision is still learnt
        g = torch.Generator().manual_seed(int(seed))
        return torch.randn(14, generator=g) * float(torch.rand(1, generator=g) < 0.5)

    noise = torch.stack([draw(x) for x in seeds]) * sigma
    q = qpos + noise
    lo, hi = ref.state_range
    bins = torch.from_numpy(state_bins(q.numpy(), ref.t.state_bins, lo, hi)) + ref.t.state_base
    out = prompt.clone()
    at = (prompt >= ref.t.state_base) & (prompt < ref.t.state_base + ref.t.state_bins)  # 14 per row, in order
    out[at] = bins.reshape(-1).to(out.dtype)
    return out, encode_chunks(ref, deltas - noise[:, None, :]), noise


def pixels(frames, mean, std, shift_seeds=None):
    """u8 [B, S, S, 3] → normalised [B, 3, S, S]; with seeds, each sample shifted by up to
    SHIFT pixels (edge-replicated), the shift drawn from its own seed."""
    x = frames.permute(0, 3, 1, 2).float() * (1 / 255)
    x = (x - torch.tensor(mean).view(1, 3, 1, 1)) / torch.tensor(std).view(1, 3, 1, 1)
    if shift_seeds is None:
        return x
    s = x.shape[-1]
    padded = F.pad(x, (SHIFT,) * 4, mode="replicate")
    out = torch.empty_like(x)
    for i, seed in enumerate(shift_seeds):
        g = torch.Generator().manual_seed(int(seed))
        dy, dx = torch.randint(0, 2 * SHIFT + 1, (2,), generator=g).tolist()
        out[i] = padded[i, :, dy:dy + s, dx:dx + s]
    return out


def lr_at(step, total, warmup, base):
    if step < warmup:
        return base * (step + 1) / warmup
    p = (step - warmup) / max(1, total - warmup)
    return base * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * p)))


def export(model, ref_dir, out, m2tok=None, decode=None, anchor=None):
    """`out/` in `vla.make_tiny`'s layout, the trained weights in place of the initial ones;
    the M²Tok is the one trained with (`m2tok`, the `--m2tok` file) — never the init's,
    whose codebooks the model did not see."""
    out.mkdir(parents=True, exist_ok=True)
    model.bake_state_rows()
    model.lm.save_pretrained(out / "lm")
    model.vision.save_pretrained(out / "vision")
    proj = {f"image_projector.{k}": v for k, v in model.image_projector.state_dict().items()}
    proj.update({f"action_projector.{k}": v for k, v in model.action_projector.state_dict().items()})
    save_file({k: v.detach().contiguous().cpu() for k, v in proj.items()}, str(out / "projectors.safetensors"))
    shutil.copy(m2tok or ref_dir / "m2tok.safetensors", out / "m2tok.safetensors")
    shutil.copy(ref_dir / "tokenizer.json", out / "tokenizer.json")
    meta = json.loads((ref_dir / "vla.json").read_text())
    meta["decode"] = decode or meta.get("decode", "autoregressive")
    meta["anchor"] = anchor or meta.get("anchor", "qpos_now")
    (out / "vla.json").write_text(json.dumps(meta, indent=1))


@torch.no_grad()
def evaluate(model, data, mean, std, batch, device):
    model.eval()
    loss, correct, slots, n = 0.0, 0, 0, len(data["frames"])
    for i in range(0, n, batch):
        sl = slice(i, min(n, i + batch))
        l, c, s = model(pixels(data["frames"][sl], mean, std).to(device), data["prompt"][sl].to(device),
                        data["mask"][sl].to(device), data["img_at"], data["ids"][sl].to(device))
        loss += l.item() * (sl.stop - sl.start)
        correct, slots = correct + int(c), slots + s
    model.train()
    return loss / n, correct / slots


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--init", type=Path, required=True, help="initial checkpoints (vla.make_tiny layout)")
    ap.add_argument("--m2tok", type=Path, help="trained M²Tok weights (m2tok.safetensors) replacing the init's")
    ap.add_argument("--data", type=Path, nargs="+", required=True,
                    help="episode files (vla.episodes layout) and/or LeRobot dataset roots")
    ap.add_argument("--frames-every", type=int, default=5, metavar="N",
                    help="LeRobot datasets (a frame at every step): every N-th step's frame is a sample "
                         "(HDF5 episodes keep the frames they store)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--text-bin", type=Path, default=Path(__file__).resolve().parents[2] / "target/release/m2tok-text",
                    help="the runtime's tokenizer program (cargo build --release)")
    ap.add_argument("--targets", choices=["to_qpos", "in_chunk", "absolute"], default="to_qpos",
                    help="deltas against the joints measured at the sample's step (to_qpos), against its "
                         "first command (in_chunk), or the commanded joints themselves (absolute: a deviation, "
                         "exported with anchor none); must match the tokenizer's --representation")
    ap.add_argument("--frame", default="480x640", help="HEIGHTxWIDTH of the stored frames")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=16, help="global batch (split across processes)")
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--warmup", type=float, default=0.05, help="fraction of the steps")
    ap.add_argument("--val", type=float, default=0.1, help="fraction of episodes held out")
    ap.add_argument("--val-every", type=int, default=200)
    ap.add_argument("--ckpt-every", type=int, default=500)
    ap.add_argument("--no-augment", action="store_true")
    ap.add_argument("--code-noise", type=float, default=0.0, metavar="P",
                    help="replace each fed-back answer code by a random code of its head with probability P "
                         "(targets unchanged): robustness to the policy's own earlier choices")
    ap.add_argument("--self-feed", type=float, default=0.0, metavar="P",
                    help="feed back, at a fraction P of the answer's slots, the policy's own teacher-forced "
                         "choices from a no-grad pass (parallel scheduled sampling), before --code-noise")
    ap.add_argument("--decode", choices=["autoregressive", "parallel"],
                    help="how the policy decodes its answer (default: the init's vla.json, else autoregressive): "
                         "parallel is one pass with zeroed action inputs, bidirectional within the answer "
                         "(vla.reference); nothing is fed back, so --code-noise and --self-feed do not apply")
    ap.add_argument("--bf16", action="store_true",
                    help="bfloat16 autocast for the forward pass (weights, optimizer and loss stay f32): 1.5x the "
                         "steps per second on a Zen 5 CPU with AVX512-BF16; evaluation and export stay f32")
    ap.add_argument("--state-embed", choices=["free", "smooth"], default="free",
                    help="state tokens' embedding rows: free (one learnt row per bin, as released) or smooth "
                         "(a learnt linear map of Fourier features of the bin's joint value: a deviation; "
                         "SmoothStateRows says why)")
    ap.add_argument("--state-octaves", type=int, default=8, help="frequencies of --state-embed smooth")
    ap.add_argument("--state-noise", type=float, default=0.0, metavar="RAD",
                    help="perturb each training sample's state by one N(0, RAD²) offset per joint and re-anchor "
                         "its target chunk there (to_qpos targets; a deviation: perturb_state says why)")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0)
    a = ap.parse_args()

    rank, world = start_processes(a.threads, a.batch)
    device = torch.device(f"cuda:{rank % torch.cuda.device_count()}" if torch.cuda.is_available() else "cpu")
    frame_hw = tuple(int(v) for v in a.frame.split("x"))
    torch.manual_seed(a.seed)
    ref = load_dir(a.init)
    if a.decode:
        ref.decode = a.decode
    ref.anchor = ANCHOR_OF[a.targets]  # what the export and this run's reference add the chunk to
    if ref.decode == "parallel" and (a.code_noise > 0 or a.self_feed > 0):
        raise SystemExit("--code-noise and --self-feed change the fed-back codes, and parallel decoding feeds none back")
    if a.state_noise > 0 and a.targets != "to_qpos":
        raise SystemExit(f"--state-noise re-anchors to_qpos targets; --targets {a.targets} does not depend on the state")
    if a.m2tok:
        check_representation(a.m2tok, a.targets)
        ref.m2tok.load_state_dict(load_file(a.m2tok))
        ref.codebooks = ref.m2tok.quantizer.normalized_codes().detach()
    text_of = text_ids(a.init / "tokenizer.json", a.text_bin)
    train_paths, val_paths = split_by_episode(expand_sources(a.data), a.val, a.seed)
    train = build_samples(ref, train_paths, frame_hw, text_of, a.targets, a.frames_every)
    val = build_samples(ref, val_paths, frame_hw, text_of, a.targets, a.frames_every) if val_paths else None
    counts = None
    if a.state_embed == "smooth":
        rel = train["prompt"] - ref.t.state_base
        rel = rel[(rel >= 0) & (rel < ref.t.state_bins)]
        counts = torch.bincount(rel.flatten(), minlength=ref.t.state_bins)
    model = TrainableVLA(ref, counts, a.state_octaves).to(device).train()
    if model.smooth is not None and rank == 0:
        sb, nb = ref.t.state_base, ref.t.state_bins
        with torch.no_grad():
            free = model.lm.get_input_embeddings().weight[sb:sb + nb][counts > 0]
            fit = model.smooth()[counts > 0]
        print(f"state rows: smooth ({2 + 2 * a.state_octaves} features), fit to the current rows of the "
              f"{int((counts > 0).sum())} visited bins within {float((fit - free).norm() / free.norm()):.3f} (relative)")
    net = DDP(model) if world > 1 else model
    params = [p for p in model.parameters() if p.requires_grad]
    decay = [p for p in params if p.ndim >= 2]
    no_decay = [p for p in params if p.ndim < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": 0.01}, {"params": no_decay, "weight_decay": 0.0}],
                            lr=a.lr)
    mean, std = ref.mean, ref.std
    a.out.mkdir(parents=True, exist_ok=True)
    step, log = 0, []
    if a.resume and (a.out / "checkpoint.pt").exists():
        ck = torch.load(a.out / "checkpoint.pt", map_location=device, weights_only=False)
        model.load_state_dict(ck["model"], strict=False)
        opt.load_state_dict(ck["opt"])
        step, log = ck["step"], ck["log"]
    n_params = sum(p.numel() for p in params)
    if rank == 0:
        (a.out / "run.json").write_text(json.dumps({
            "init": str(a.init), "m2tok": str(a.m2tok) if a.m2tok else None, "train_episodes": [str(p) for p in train_paths],
            "val_episodes": [str(p) for p in val_paths], "train_samples": len(train["frames"]),
            "val_samples": 0 if val is None else len(val["frames"]), "params": n_params,
            "batch": a.batch, "lr": a.lr, "steps": a.steps, "seed": a.seed, "world": world,
            "augment": not a.no_augment, "frame": a.frame, "frames_every": a.frames_every,
            "code_noise": a.code_noise, "bf16": a.bf16, "state_embed": a.state_embed, "state_noise": a.state_noise,
            "self_feed": a.self_feed, "decode": ref.decode, "targets": a.targets}, indent=1))
    local = a.batch // world
    warmup = max(1, int(a.warmup * a.steps))
    bar = tqdm(total=a.steps, initial=step, disable=rank != 0, dynamic_ncols=True)
    t0, epoch = time.time(), 0
    n = len(train["frames"])
    if n < a.batch:
        raise SystemExit(f"{n} training samples are fewer than one global batch of {a.batch}")
    while step < a.steps:
        for gb in global_batches(n, a.batch, a.seed, epoch):
            if step >= a.steps:
                break
            mine = gb[rank * local:(rank + 1) * local]
            # One seed per sample and step, whichever process takes it; a salt per use.
            seeds_of = lambda salt: [a.seed * 1_000_003 + step * 7919 + int(i) + salt for i in mine]  # noqa: E731
            seeds = None if a.no_augment else seeds_of(0)
            pix = pixels(train["frames"][mine], mean, std, seeds).to(device)
            for group in opt.param_groups:
                group["lr"] = lr_at(step, a.steps, warmup, a.lr)
            target, prompt = train["ids"][mine], train["prompt"][mine]
            if a.state_noise > 0:
                prompt, target, _ = perturb_state(ref, prompt, train["qpos"][mine], train["deltas"][mine],
                                                  a.state_noise, seeds_of(0x57A7E))
            fed = target
            if a.self_feed > 0:
                with torch.no_grad():
                    model.eval()
                    own = model(pix, prompt.to(device), train["mask"][mine].to(device),
                                train["img_at"], target.to(device), choices=True)[3].cpu()
                    model.train()
                fed = mix_codes(target, own, a.self_feed, seeds_of(0xFEED))
            fed = corrupt_codes(fed, model.heads, model.codes, a.code_noise, seeds_of(0x5EED))
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=a.bf16):
                loss, correct, slots = net(pix, prompt.to(device), train["mask"][mine].to(device),
                                           train["img_at"], target.to(device), inputs=fed.to(device))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gnorm = torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            step += 1
            stats = torch.tensor([loss.item(), float(correct), float(slots)])
            if world > 1:
                dist.all_reduce(stats)
                stats[0] /= world
            entry = {"step": step, "loss": stats[0].item(), "acc": (stats[1] / stats[2]).item(),
                     "lr": opt.param_groups[0]["lr"], "grad_norm": float(gnorm), "epoch": epoch,
                     "seconds": time.time() - t0}
            if val is not None and rank == 0 and (step % a.val_every == 0 or step == a.steps):
                entry["val_loss"], entry["val_acc"] = evaluate(model, val, mean, std, a.batch, device)
            log.append(entry)
            if rank == 0:
                bar.update(1)
                bar.set_postfix(loss=f"{entry['loss']:.4f}", acc=f"{entry['acc']:.3f}")
                if step % a.ckpt_every == 0 or step == a.steps:
                    torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "step": step, "log": log},
                               a.out / "checkpoint.pt")
                    with open(a.out / "log.jsonl", "w") as f:
                        f.write("".join(json.dumps(e) + "\n" for e in log))
        epoch += 1
    if rank == 0:
        bar.close()
        with open(a.out / "log.jsonl", "w") as f:
            f.write("".join(json.dumps(e) + "\n" for e in log))
        export(model, a.init, a.out / "model", a.m2tok, ref.decode, ref.anchor)
        last = log[-1]
        val_txt = f", val loss {last['val_loss']:.4f} acc {last['val_acc']:.3f}" if "val_loss" in last else ""
        print(f"trained {step} steps ({n_params / 1e6:.2f} M parameters, {len(train['frames'])} samples) in "
              f"{time.time() - t0:.1f} s; loss {last['loss']:.4f}, token accuracy {last['acc']:.3f}{val_txt}; "
              f"model in {a.out / 'model'}")
    if world > 1:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
