"""PyTorch reference of one VLA policy step (SPEC §2), with Hugging Face transformers'
`Qwen2ForCausalLM` and `SiglipVisionModel`, the projectors and M²Tok: the semantics the
Rust `Policy` must reproduce, stage by stage.

One step: RGB frame (u8, H × W × 3) → PIL bicubic resize to the tower's size (as
`SiglipImageProcessor` does: u8 result, then ×1/255, then (x − mean) / std) → SigLIP up to
`hidden_states[-2]` → image projector → prompt → Qwen2.5 prefill with a KV cache → greedy
decoding of the answer with forced specials and head-restricted action logits, each action
token fed back through the conversion module → M²Tok decoder for both arms → anchor.

Prompt (ids; the image positions carry projected vision features instead of embeddings):
  <s> <sot> text[text_len] <eot> <left_arm_sost> state[7] <left_arm_eost>
  <right_arm_sost> state[7] <right_arm_eost> <soi> image[tokens] <eoi>
Text is truncated to `text_len` ids (the first ones are kept) or right-padded with <pad>;
pads are masked out of attention (keys), and positions run 0, 1, 2, ... over every slot,
pads included (what transformers does given an attention mask and no position ids).
*(inferred)* SPEC's total of 317 prompt positions implies 38 text slots; its "40 tokens"
gives 319. `text_len` is a config value; both are served.

Answer: [<left_arm_soa> a(h0) … a(h7) <left_arm_eoa>] × R, the same for the right arm,
then </s>. Specials are forced; at the slot of head i only the ids act_base + i·codes …
+ codes − 1 are eligible. The embedding of a generated action token is the action
projector applied to the L2-normalised code vector of (head i, code).

Two decodings (`vla.json`'s "decode"; the model file's `m2tok.vla.decode`):
- "autoregressive" (SPEC's greedy decoding): one pass per action token, each chosen code
  fed back; the state one position before a slot chooses it.
- "parallel" (SPEC's one-pass mode, as OpenVLA-OFT decodes): after the prefill (prompt and
  the first <soa>), ONE pass over the rest of the answer up to the last <eoa>, every action
  slot's input a zero vector and the specials in their places; the positions of that block
  attend to the whole prompt and to each other (bidirectional within the block, pads still
  masked), and each slot's own output state chooses its code. *(inferred: the released
  code's parallel mode builds a bidirectional copy of the LM with zeroed action inputs; which
  state reads which slot and where the block starts are our choices, kept identical in the
  trainer, this reference and the Rust runtime.)* Nothing chosen is fed back, so decoding is
  exactly what training scores: no exposure bias within the chunk, and one pass instead of
  one per token.
"""
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from PIL import Image


DECODES = ("autoregressive", "parallel")
# What the decoded chunk is added to (vla.json's "anchor"; the model file's
# `m2tok.vla.action.anchor`): the joints measured now (SPEC's inferred inverse), or nothing.
ANCHORS = ("qpos_now", "none")


def parallel_mask(mask, block_at, dtype=torch.float32):
    """The additive mask [B, 1, L, L] of a parallel-decoding sequence with key mask `mask`
    [B, L] (0 for pads): causal over the positions before `block_at` (the prompt and the
    first <soa>), every position from `block_at` on sees all of them and every other block
    position; pads are seen by none. The trainer uses it whole, `step` its block rows."""
    b, n = mask.shape
    allowed = torch.ones(n, n, dtype=torch.bool, device=mask.device).tril()
    allowed[block_at:, block_at:] = True
    allowed = allowed[None] & mask.bool()[:, None, :]
    out = torch.zeros(b, 1, n, n, dtype=dtype, device=mask.device)
    out.masked_fill_(~allowed[:, None], torch.finfo(dtype).min)
    return out


def answer_block(embed, t, heads, latent_steps):
    """Input embeddings [1, G·(h+2) − 1, H] of the parallel block: per group h zero rows, its
    <eoa>, then the next group's <soa> (none after the last <eoa>); and the block row of each
    action slot, in answer order."""
    rows, slot_rows = [], []
    groups = [(t.left_soa, t.left_eoa)] * latent_steps + [(t.right_soa, t.right_eoa)] * latent_steps
    hid = embed.weight.shape[1]
    for g, (_, eoa) in enumerate(groups):
        for _ in range(heads):
            slot_rows.append(len(rows))
            rows.append(torch.zeros(hid, dtype=embed.weight.dtype))
        rows.append(embed(torch.tensor(eoa)))
        if g + 1 < len(groups):
            rows.append(embed(torch.tensor(groups[g + 1][0])))
    return torch.stack(rows)[None], slot_rows


@dataclass
class Specials:
    base_len: int
    state_bins: int
    action_tokens: int

    NAMES = ("bos", "eos", "pad", "soi", "eoi", "sot", "eot", "left_soa", "left_eoa", "right_soa",
             "right_eoa", "left_sost", "left_eost", "right_sost", "right_eost")

    def __getattr__(self, name):
        if name in Specials.NAMES:
            return self.base_len + Specials.NAMES.index(name)
        raise AttributeError(name)

    @property
    def state_base(self):
        return self.base_len + len(Specials.NAMES)

    @property
    def act_base(self):
        return self.state_base + self.state_bins

    @property
    def vocab_size(self):
        return self.act_base + self.action_tokens


def mlp(dims):
    """nn.Sequential(Linear, GELU, Linear, GELU, Linear): keys 0, 2, 4."""
    layers = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2:
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


def pil_bicubic(frame, size):
    """u8 [H, W, 3] → u8 [size, size, 3], PIL's BICUBIC as SiglipImageProcessor resizes."""
    return np.asarray(Image.fromarray(frame, "RGB").resize((size, size), Image.BICUBIC, reducing_gap=None))


def preprocess(frame, size, mean, std):
    """u8 frame → float32 [3, size, size] pixel values."""
    x = pil_bicubic(frame, size).astype(np.float32) * np.float32(1 / 255)
    x = (x - np.array(mean, np.float32)) / np.array(std, np.float32)
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))


def state_bins(qpos, bins, lo, hi):
    """Absolute joints → bin indices: clip to [lo, hi], `bins` uniform bins."""
    q = np.clip(np.asarray(qpos, np.float64), lo, hi)
    return np.minimum(np.floor((q - lo) / (hi - lo) * bins).astype(np.int64), bins - 1)


class ReferencePolicy:
    """The VLA of SPEC §2 around transformers' models; `step` returns every stage."""

    def __init__(self, lm, vision, image_projector, action_projector, m2tok, specials: Specials,
                 text_len=40, state_range=(-3.0, 3.0), mean=(0.5,) * 3, std=(0.5,) * 3, dtype=torch.float32,
                 decode="autoregressive", anchor="qpos_now"):
        if decode not in DECODES:
            raise ValueError(f"decode {decode!r} is not one of {DECODES}")
        if anchor not in ANCHORS:
            raise ValueError(f"anchor {anchor!r} is not one of {ANCHORS}")
        self.decode, self.anchor = decode, anchor
        self.lm, self.vision = lm.eval().to(dtype), vision.eval().to(dtype)
        self.image_projector = image_projector.eval().to(dtype)
        self.action_projector = action_projector.eval().to(dtype)
        self.m2tok = m2tok.eval()
        self.t, self.text_len, self.state_range = specials, text_len, state_range
        self.mean, self.std, self.dtype = mean, std, dtype
        c = m2tok.config
        self.heads, self.codes, self.latent_steps = c.quant_heads, c.codes, c.latent_steps
        self.codebooks = m2tok.quantizer.normalized_codes().detach()  # [h, N, d]

    def prompt_ids(self, text_ids, qpos):
        t = self.t
        text = [int(i) for i in text_ids][:self.text_len]
        pads = self.text_len - len(text)
        bins = state_bins(qpos, t.state_bins, *self.state_range) + t.state_base
        n_img = self.vision.config.image_size // self.vision.config.patch_size
        ids = [t.bos, t.sot] + text + [t.pad] * pads + [t.eot, t.left_sost] + bins[:7].tolist() + \
              [t.left_eost, t.right_sost] + bins[7:].tolist() + [t.right_eost, t.soi]
        img_at = len(ids)
        ids += [t.pad] * (n_img * n_img) + [t.eoi]
        mask = [1] * len(ids)
        for i in range(2 + len(text), 2 + self.text_len):
            mask[i] = 0
        return ids, img_at, mask

    def action_embedding(self, head, code):
        return self.action_projector(self.codebooks[head, code].to(self.dtype))

    @torch.no_grad()
    def step(self, frame, qpos, text_ids):
        """Every stage's output, and `times` (seconds per stage; `decode` per pass)."""
        t, lm = self.t, self.lm
        cfg = self.vision.config
        clock = [time.perf_counter()]
        times = {}

        def mark(name):
            clock.append(time.perf_counter())
            times[name] = clock[-1] - clock[-2]

        pix = preprocess(frame, cfg.image_size, self.mean, self.std)
        out = {"pixels": pix.numpy(), "times": times}
        mark("preprocess")
        # The tower's last layer is skipped as the Rust file omits it: hidden_states[-2] is
        # the output of layer L-1; running the full tower and discarding layer L would
        # time work the VLA does not need.
        feats = self.vision_features(pix[None].to(self.dtype))
        mark("vision")
        out["vision"] = feats.float().numpy()
        img = self.image_projector(feats)
        mark("projector")
        out["projector"] = img.float().numpy()
        ids, img_at, mask = self.prompt_ids(text_ids, qpos)
        ids.append(t.left_soa)
        mask.append(1)
        out["prompt_ids"] = np.array(ids, np.int64)
        embed = lm.get_input_embeddings()
        x = embed(torch.tensor(ids)[None])
        x[0, img_at:img_at + len(img)] = img
        mask_t = torch.tensor(mask)[None]
        res = lm(inputs_embeds=x, attention_mask=mask_t, use_cache=True, output_hidden_states=True)
        past = res.past_key_values
        mark("prefill")
        times["decode"] = []
        out["prefill_hidden"] = res.hidden_states[-1][0, -1].float().numpy()  # after the final norm
        logits = res.logits[0, -1]
        out["prefill_logits"] = logits[t.act_base:t.act_base + self.codes].float().numpy()
        chosen, step_logits = [], []
        if self.decode == "parallel":
            x, slot_rows = answer_block(embed, t, self.heads, self.latent_steps)
            n = len(mask)
            am = parallel_mask(torch.tensor([mask + [1] * x.shape[1]]), n, x.dtype)[:, :, n:]
            res = lm(inputs_embeds=x.to(self.dtype), attention_mask=am, past_key_values=past, use_cache=True)
            for s, r in enumerate(slot_rows):
                h = s % self.heads
                lo = t.act_base + h * self.codes
                row = res.logits[0, r, lo:lo + self.codes].float()
                step_logits.append(row.numpy())
                chosen.append(h * self.codes + int(row.argmax()))
            clock.append(time.perf_counter())
            times["decode"].append(clock[-1] - clock[-2])
        else:
            arms = (("left", t.left_soa, t.left_eoa), ("right", t.right_soa, t.right_eoa))
            groups = [(arm, s) for arm in arms for s in range(self.latent_steps)]
            for g, (arm, _) in enumerate(groups):
                for h in range(self.heads):
                    lo = t.act_base + h * self.codes
                    row = logits[lo:lo + self.codes].float()
                    step_logits.append(row.numpy())
                    code = int(row.argmax())
                    chosen.append(h * self.codes + code)
                    last_group = g == len(groups) - 1
                    if h == self.heads - 1 and last_group:
                        break  # the rest of the answer is forced and feeds nothing
                    e = self.action_embedding(h, code)[None, None]
                    if h == self.heads - 1:
                        # Forced: this arm's <eoa>, then the next group's <soa>.
                        nxt = groups[g + 1][0][1]
                        e = torch.cat([e, embed(torch.tensor([[arm[2], nxt]]))], 1)
                    mask_t = torch.cat([mask_t, torch.ones(1, e.shape[1], dtype=mask_t.dtype)], 1)
                    res = lm(inputs_embeds=e, attention_mask=mask_t, past_key_values=past, use_cache=True)
                    past, logits = res.past_key_values, res.logits[0, -1]
                    clock.append(time.perf_counter())
                    times["decode"].append(clock[-1] - clock[-2])
        out["action_ids"] = np.array(chosen, np.int64)  # head·codes + code, left arm first
        out["step_logits"] = np.stack(step_logits)
        n = self.latent_steps * self.heads
        ids_t = torch.tensor(chosen).view(2, n)
        clock.append(time.perf_counter())
        deltas = self.m2tok.decode(ids_t).numpy()  # [2, T, 7]
        out["deltas"] = np.concatenate([deltas[0], deltas[1]], -1)
        # The runtime's `m2tok.vla.action.anchor`: qpos_now adds the measured joints, none
        # takes the decoded chunk as joint targets (a tokenizer trained on absolute chunks).
        base = np.asarray(qpos, np.float32)[None] if self.anchor == "qpos_now" else np.float32(0)
        out["chunk"] = out["deltas"] + base
        mark("m2tok")
        times["total"] = clock[-1] - clock[0]
        return out

    def vision_features(self, pix):
        """`hidden_states[-2]` of the tower for one image."""
        return tower_features(self.vision, pix)[0]


def tower_features(vision, pix):
    """`hidden_states[-2]` of the tower for a batch `pix` [B, 3, S, S]: the embeddings and
    all layers but the last (the layers the Rust file stores)."""
    vm = getattr(vision, "vision_model", vision)
    x = vm.embeddings(pix)
    for layer in vm.encoder.layers[:-1]:
        x = layer(x, None)
        x = x[0] if isinstance(x, tuple) else x
    return x


def load_dir(d, dtype=torch.float32):
    """A ReferencePolicy from a directory `make_tiny` wrote."""
    import json
    from safetensors.torch import load_file
    from transformers import Qwen2ForCausalLM, SiglipVisionModel

    from m2tok.model import M2Tok, M2TokConfig

    d = Path(d)
    meta = json.loads((d / "vla.json").read_text())
    lm = Qwen2ForCausalLM.from_pretrained(d / "lm", dtype=torch.float32)
    vision = SiglipVisionModel.from_pretrained(d / "vision", dtype=torch.float32)
    proj = load_file(d / "projectors.safetensors")
    img = mlp(meta["image_dims"])
    img.load_state_dict({k.removeprefix("image_projector."): v for k, v in proj.items()
                         if k.startswith("image_projector.")})
    act = mlp(meta["action_dims"])
    act.load_state_dict({k.removeprefix("action_projector."): v for k, v in proj.items()
                         if k.startswith("action_projector.")})
    m2 = M2Tok(M2TokConfig(**meta["m2tok"]))
    m2.load_state_dict(load_file(d / "m2tok.safetensors"))
    sp = Specials(meta["base_len"], meta["state_bins"], m2.config.quant_heads * m2.config.codes)
    return ReferencePolicy(lm, vision, img, act, m2, sp, text_len=meta["text_len"], dtype=dtype,
                           decode=meta.get("decode", "autoregressive"), anchor=meta.get("anchor", "qpos_now"))
